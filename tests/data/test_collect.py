"""Collection: labels by the paper's definitions, reproducibility, workers, resume after kill -9."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_test.data import (
    DatasetWriter,
    collect_dataset,
    label_episode,
    load_dataset,
    read_manifest,
)
from torchrl_test.data.collect import EpisodeRunner, segment_ids, task_config
from torchrl_test.skills import GOAL_DIM, Skill, goal_distance

REPO = Path(__file__).resolve().parents[2]


def _state(ee_x=0.0, leg_x=0.0, depth=0.0):
    s = torch.zeros(GOAL_DIM)
    s[3] = s[10] = 1.0  # identity quaternions
    s[0], s[7], s[14] = ee_x, leg_x, depth
    return s


def _hand_rollout():
    """Five steps: pick (2 steps, terminates), reach (2 steps, terminates), insert (1 step, cut)."""
    skills = [Skill.PICK, Skill.PICK, Skill.REACH, Skill.REACH, Skill.INSERT]
    next_achieved = torch.stack([_state(ee_x=0.01), _state(ee_x=0.03), _state(0.03, leg_x=0.05),
                                 _state(0.03, leg_x=0.08), _state(0.03, leg_x=0.09)])
    achieved = torch.cat([_state()[None], next_achieved[:-1]])
    done = torch.tensor([False, True, False, True, False]).unsqueeze(-1)
    n = len(skills)
    flag = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict({
        "skill": torch.tensor([int(z) for z in skills]), "timestep": torch.arange(n),
        "state": {"achieved": achieved}, "goal": torch.zeros(n, GOAL_DIM), "action": torch.zeros(n, 7),
        "skill_done": flag.clone(), "done": flag.clone(),
        "next": {"state": {"achieved": next_achieved}, "skill_done": done, "goal": torch.zeros(n, GOAL_DIM),
                 "reward": torch.zeros(n, 1), "done": flag.clone(), "success": flag.clone()},
    }, batch_size=[n])


def test_goals_and_rewards_on_a_hand_checked_episode():
    rows = label_episode(_hand_rollout(), episode=3, segment_offset=10, furniture="stool")
    assert rows["segment"].tolist() == [10, 10, 11, 11, 12]
    assert rows["episode"].tolist() == [3] * 5 and rows["furniture"].tolist() == [1] * 5
    assert rows["next_skill"].tolist() == [1, 1, 2, 2, 2]  # the last segment repeats its own skill
    # g_t: the segment's terminal state (beta_z = 1 there); the cut insert segment: its last state.
    assert rows["goal"][0, 0] == pytest.approx(0.03) and rows["goal"][1, 0] == pytest.approx(0.03)
    assert rows["goal"][2, 7] == pytest.approx(0.08) and rows["goal"][3, 7] == pytest.approx(0.08)
    assert rows["goal"][4, 7] == pytest.approx(0.09)
    # r = -1 - d + 1 * beta. pick: d = 10 * |ee - g_ee|; reach: d = 10 * |leg - g_leg|.
    expected = [-1 - 0.2, -1 + 1.0, -1 - 0.3, -1 + 1.0, -1]
    assert rows["next", "reward"].squeeze(-1).tolist() == pytest.approx(expected, abs=1e-5)
    # the reward-to-go sums to the end of the step's segment (steps 0-1, 2-3, 4)
    rtg = [expected[0] + expected[1], expected[1], expected[2] + expected[3], expected[3], expected[4]]
    assert rows["return_to_go"].squeeze(-1).tolist() == pytest.approx(rtg, abs=1e-5)
    assert "task_goal" in rows.keys() and ("next", "task_reward") in rows.keys(True)
    assert "skill_done" not in rows.keys()  # root copies of the previous step's flags are dropped


def test_segments_split_at_termination_and_at_a_skill_change_without_one():
    skill = torch.tensor([0, 0, 0, 1, 1, 0, 0, 1])
    done = torch.tensor([0, 1, 0, 0, 0, 0, 1, 1], dtype=torch.bool)
    # pick terminates at 1; pick 2 is cut by reach (no termination); reach cut by a re-pick.
    assert segment_ids(skill, done).tolist() == [0, 0, 1, 2, 2, 3, 3, 4]


def test_label_episode_rejects_batched_or_incomplete_rollouts():
    with pytest.raises(ValueError, match="one episode"):
        label_episode(_hand_rollout().unsqueeze(0), episode=0)
    with pytest.raises(KeyError, match="skill_done"):
        label_episode(_hand_rollout().exclude(("next", "skill_done")), episode=0)


def test_real_episodes_follow_the_paper_definitions(small_dataset):
    td = load_dataset(small_dataset)[:]
    seg, ep = td["segment"], td["episode"]
    assert (torch.diff(seg) >= 0).all() and (torch.diff(seg) <= 1).all() and seg[0] == 0
    assert (torch.diff(ep) >= 0).all()
    last = torch.ones_like(seg, dtype=torch.bool)
    last[:-1] = seg[1:] != seg[:-1]
    skill_done = td["next", "skill_done"].squeeze(-1)
    assert not skill_done[~last].any()  # beta_z = 1 only where a segment ends
    for s in seg.unique():
        m = seg == s
        end = td["next", "state", "achieved"][m][-1]
        assert torch.equal(td["goal"][m], end.expand_as(td["goal"][m]))
        assert td["skill"][m].unique().numel() == 1
    d = goal_distance(td["next", "state", "achieved"], td["goal"], td["skill"])
    expected = -1.0 - d + 1.0 * skill_done.float()
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), expected)
    for s in seg.unique():  # the reward-to-go: to the segment's end
        m = seg == s
        r = td["next", "reward"][m].squeeze(-1)
        torch.testing.assert_close(td["return_to_go"][m].squeeze(-1), r.flip(0).cumsum(0).flip(0))
    for e in ep.unique():
        m = ep == e
        assert td["timestep"][m].tolist() == list(range(int(m.sum())))
        assert td["next", "done"][m].squeeze(-1).tolist() == [False] * (int(m.sum()) - 1) + [True]
        segs = seg[m].unique()
        seg_skills = [int(td["skill"][seg == s][0]) for s in segs]
        nexts = [int(td["next_skill"][seg == s][0]) for s in segs]
        assert nexts == seg_skills[1:] + seg_skills[-1:]


def test_same_seed_same_checksum_and_another_seed_differs(small_dataset, small_config, tmp_path):
    reference = read_manifest(small_dataset)["checksums"]["sha256"]
    collect_dataset(tmp_path / "again", **small_config, flush_every=1)
    assert read_manifest(tmp_path / "again")["checksums"]["sha256"] == reference
    collect_dataset(tmp_path / "other", **{**small_config, "seed": 1})
    assert read_manifest(tmp_path / "other")["checksums"]["sha256"] != reference


def test_an_episode_depends_only_on_its_index():
    runner = EpisodeRunner("square_table", seed=0)
    second = runner(1)
    assert torch.equal(EpisodeRunner("square_table", seed=0)(1)["action"], second["action"])


def test_segment_target_stops_at_the_first_episode_reaching_it(tmp_path):
    rb = collect_dataset(tmp_path / "seg", num_segments=9, seed=0, progress=False)
    td = rb[:]
    assert len(td["segment"].unique()) >= 9
    assert len(td["segment"][td["episode"] < td["episode"].max()].unique()) < 9


def test_a_larger_target_extends_a_dataset_into_what_one_collection_gives(tmp_path):
    collect_dataset(tmp_path / "grown", num_segments=5, seed=0, progress=False)
    small = read_manifest(tmp_path / "grown")
    rb = collect_dataset(tmp_path / "grown", num_segments=12, seed=0, progress=False)
    grown = read_manifest(tmp_path / "grown")
    collect_dataset(tmp_path / "fresh", num_segments=12, seed=0, progress=False)
    fresh = read_manifest(tmp_path / "fresh")
    assert grown["checksums"] == fresh["checksums"] and grown["counts"] == fresh["counts"]
    assert grown["config"] == fresh["config"] and len(rb) == fresh["counts"]["steps"] > small["counts"]["steps"]
    assert grown["extended_from"] == [{"config": small["config"], "episodes": small["counts"]["episodes"],
                                       "sha256": small["checksums"]["sha256"]}]
    assert [s["start_episode"] for s in grown["sessions"]] == [0, small["counts"]["episodes"]]
    assert not (tmp_path / "grown" / "collecting").exists()


def test_task_overrides_set_the_initial_states_and_are_recorded(tmp_path):
    # The top placed in a narrow band far from the default range: every episode starts there, the
    # manifest records the override, and a list from a Hydra or JSON config is taken as a tuple.
    band = [-0.15, -0.149]
    rb = collect_dataset(tmp_path / "far", num_episodes=2, seed=0, progress=False, max_steps=3, task={"top_y": band})
    top_y = rb[:]["state", "top_pose"][:, 1]
    assert bool(((top_y >= band[0] - 1e-6) & (top_y <= band[1] + 1e-6)).all())
    task = read_manifest(tmp_path / "far")["config"]["task"]
    assert task["top_y"] == band and task["max_steps"] == 3
    assert task_config({"top_y": band, "cell": {"vision_noise": 0.002}}).cell.vision_noise == 0.002
    with pytest.raises(ValueError, match="'top_z'"):
        task_config({"top_z": band})
    with pytest.raises(ValueError, match="'noise'"):
        task_config({"cell": {"noise": 0.1}})
    with pytest.raises(FileExistsError):  # another configuration in the same directory is refused
        collect_dataset(tmp_path / "far", num_episodes=2, seed=0, progress=False, max_steps=3)


def test_a_manifest_without_a_later_option_is_read_with_its_default(tmp_path):
    # A dataset whose manifest lacks a field of today's configuration (written before it existed)
    # is read as collected with that field's default: a collection at the default reuses it, a
    # collection at another value is refused.
    path = tmp_path / "old"
    collect_dataset(path, num_episodes=1, seed=0, progress=False, max_steps=3)
    manifest = json.loads((path / "manifest.json").read_text())
    del manifest["config"]["heuristic"]["insert_patience"]
    (path / "manifest.json").write_text(json.dumps(manifest))
    reopened = collect_dataset(path, num_episodes=1, seed=0, progress=False, max_steps=3)
    assert len(reopened) == 3
    with pytest.raises(FileExistsError, match="heuristic"):
        collect_dataset(path, num_episodes=1, seed=0, progress=False, max_steps=3, heuristic={"insert_patience": 1})


def test_bad_collection_arguments(tmp_path):
    with pytest.raises(ValueError, match="not both"):
        collect_dataset(tmp_path / "a", num_segments=3, num_episodes=3)
    with pytest.raises(ValueError, match=">= 1"):
        collect_dataset(tmp_path / "a", num_episodes=0)
    with pytest.raises(ValueError, match="num_workers"):
        collect_dataset(tmp_path / "a", num_episodes=1, num_workers=0)


def test_an_uncommitted_batch_is_dropped_on_resume(small_dataset, small_config, tmp_path, monkeypatch):
    """A crash after rows reached the storage but before their commit: the rerun overwrites them."""
    path = tmp_path / "crash"
    original = DatasetWriter.append

    def crash_on_second_batch(self, episodes):
        if self.counts["episodes"] >= 1:
            self.rb.extend(episodes)  # the rows land on disk ...
            raise KeyboardInterrupt  # ... and the process dies before the manifest commit
        original(self, episodes)

    monkeypatch.setattr(DatasetWriter, "append", crash_on_second_batch)
    with pytest.raises(KeyboardInterrupt):
        collect_dataset(path, **small_config, flush_every=1)
    monkeypatch.setattr(DatasetWriter, "append", original)
    manifest = read_manifest(path)
    assert manifest["status"] == "collecting" and manifest["counts"]["episodes"] == 1
    collect_dataset(path, **small_config, flush_every=1)
    assert read_manifest(path)["checksums"] == read_manifest(small_dataset)["checksums"]


def _committed(path):
    try:
        return json.loads((path / "manifest.json").read_text())["counts"]["episodes"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


def _children(pid):
    """Live child processes of ``pid`` (Linux /proc; empty elsewhere)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.parametrize("workers", [1, 2])
def test_kill_9_mid_collection_then_resume_equals_an_uninterrupted_run(tmp_path, workers):
    config = dict(furniture="square_table", num_episodes=6, seed=3, progress=False)
    path = tmp_path / "killed"
    code = (f"from torchrl_test.data import collect_dataset; "
            f"collect_dataset({str(path)!r}, flush_every=1, num_workers={workers}, **{config!r})")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while _committed(path) < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    children = _children(proc.pid)
    assert workers == 1 or len(children) >= workers or not Path("/proc").exists()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 10
    while any(_alive(c) for c in children):
        assert time.monotonic() < deadline, f"workers {children} outlived the killed collection"
        time.sleep(0.1)
    manifest = read_manifest(path)
    assert manifest["status"] == "collecting", "the run finished before it could be killed"
    assert 2 <= manifest["counts"]["episodes"] < 6
    rb = collect_dataset(path, **config, flush_every=1)
    reference = collect_dataset(tmp_path / "uninterrupted", **config)
    assert read_manifest(path)["checksums"] == read_manifest(tmp_path / "uninterrupted")["checksums"]
    assert rb[:]["episode"].tolist() == reference[:]["episode"].tolist()
    assert not (path / "collecting").exists()


def test_two_worker_processes_give_the_same_dataset(small_dataset, small_config, tmp_path):
    collect_dataset(tmp_path / "two", **small_config, num_workers=2)
    assert read_manifest(tmp_path / "two")["checksums"] == read_manifest(small_dataset)["checksums"]


def test_a_family_is_collected_in_blocks_of_pieces_each_to_its_cap(tmp_path):
    from torchrl_test.data.dataset import dataset_furniture, furniture_id
    from torchrl_test.envs.family import furniture_family
    from torchrl_test.envs.task import step_cap

    pieces = furniture_family([5, 9])  # 0.86 and 0.81 turns: short episodes
    rb = collect_dataset(tmp_path / "fam", furniture=pieces, num_episodes=3, episodes_per_piece=2, progress=False,
                         max_steps=None)
    td = rb[:]
    ids = [furniture_id(p) for p in pieces]
    assert [int(td["furniture"][td["episode"] == e].unique().item()) for e in range(3)] == [ids[0], ids[0], ids[1]]
    manifest = read_manifest(tmp_path / "fam")
    assert manifest["furniture"] == ["family_5", "family_9"] and manifest["config"]["episodes_per_piece"] == 2
    assert dataset_furniture(manifest) == pieces and manifest["config"]["task"]["max_steps"] is None
    steps = [int((td["episode"] == e).sum()) for e in range(3)]
    assert all(n <= step_cap(pieces[e // 2]) for e, n in enumerate(steps))
    # the same pieces in two workers: the same bytes; another family under that path: refused
    two = collect_dataset(tmp_path / "fam2", furniture=pieces, num_episodes=3, episodes_per_piece=2, progress=False,
                          num_workers=2)
    assert read_manifest(tmp_path / "fam2")["checksums"] == manifest["checksums"] and len(two) == len(rb)
    with pytest.raises(FileExistsError, match="furniture"):
        collect_dataset(tmp_path / "fam", furniture=pieces[::-1], num_episodes=3, episodes_per_piece=2, progress=False)
    with pytest.raises(ValueError, match="twice"):
        collect_dataset(tmp_path / "fam3", furniture=[pieces[0], pieces[0]], num_episodes=1, progress=False)
    with pytest.raises(ValueError, match="empty"):
        collect_dataset(tmp_path / "fam3", furniture=[], num_episodes=1, progress=False)
    with pytest.raises(ValueError, match="episodes_per_piece"):
        collect_dataset(tmp_path / "fam3", furniture=pieces, num_episodes=1, episodes_per_piece=0, progress=False)
    assert not (tmp_path / "fam3").exists()


def test_a_family_dataset_config_stays_in_the_development_seeds():
    from recipes.utils import dataset_pieces, load_config

    dataset = load_config("collect", ["dataset=family"])["dataset"]
    pieces = dataset_pieces(dataset)
    assert [p.name for p in pieces[:2]] == ["family_0", "family_1"] and len(pieces) == 100
    assert dataset["heuristic"] == load_config("collect")["dataset"]["heuristic"]  # the square table's settings
    with pytest.raises(ValueError, match="development range"):
        dataset_pieces({**dataset, "family": {"first_seed": 9990, "pieces": 20}})
