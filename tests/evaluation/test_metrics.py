"""Metrics on hand-made episodes equal hand-computed values; table writers."""

import csv
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_test.envs.observations import PROPRIO, PROPRIO_DIM, VISION, VISION_DIM
from torchrl_test.evaluation import (
    aggregate,
    aggregate_seeds,
    episode_metrics,
    mean_ci,
    normalized_return,
    return_steps_correlation,
    seed_ci,
    t_quantile,
    tracked_tip_error,
)
from torchrl_test.evaluation import metrics as metrics_module
from torchrl_test.evaluation.metrics import MAX_STEPS
from torchrl_test.evaluation.report import (
    markdown_table1,
    markdown_table2,
    table1_rows,
    table2_rows,
    write_csv,
)


def _episode(skills, rewards, success_last):
    n = len(skills)
    success = torch.zeros(n, 1, dtype=torch.bool)
    success[-1] = success_last
    return TensorDict({"skill": torch.tensor(skills), ("next", "reward"): torch.tensor(rewards).reshape(n, 1),
                       ("next", "success"): success}, batch_size=[n])


def test_successful_episode():
    m = episode_metrics(_episode([0, 0, 0, 1, 2, 3, 4, 3], [-1.0, -0.5, 4.0, 4.5, 4.0, -0.2, 4.9, 5.0], True))
    assert m["success"] == 1.0 and m["steps"] == 8.0 and m["episode_steps"] == 8.0
    assert m["return"] == pytest.approx(20.7)
    assert [m[f"steps_{s}"] for s in ("pick", "reach", "insert", "screw", "adjust")] == [3, 1, 1, 2, 1]


def test_failure_counts_at_the_cap():
    m = episode_metrics(_episode([0] * 5, [-1.0] * 5, False))  # e.g. the leg dropped after 5 steps
    assert m["success"] == 0.0 and m["steps"] == float(MAX_STEPS) and m["episode_steps"] == 5.0 and m["return"] == -5.0
    assert episode_metrics(_episode([0] * 5, [-1.0] * 5, False), max_steps=10)["steps"] == 10.0


def test_tracked_tip_error_by_hand():
    # Three steps; the pads hold the leg in the last two, where the tracked tip (hole estimate less
    # the tip's offset to it) is 3 mm and then 4 mm (0, 4, 0) off the true tip.
    hole, tip, pads = VISION.slice("hole_pos"), VISION.slice("tip_offset"), PROPRIO.slice("pad_force")
    vision = torch.zeros(3, VISION_DIM)
    vision[:, hole] = torch.tensor([0.1, 0.2, 0.05])  # estimated hole position
    vision[:, tip] = torch.tensor([[0.0, 0.0, 0.10], [0.0, 0.0, 0.10], [0.0, 0.0, 0.10]])
    true = vision[:, hole] - vision[:, tip]
    true[1] += torch.tensor([0.003, 0.0, 0.0])
    true[2] += torch.tensor([0.0, 0.004, 0.0])
    true[0] += torch.tensor([0.0, 0.0, 0.5])  # not held: ignored
    proprio = torch.zeros(3, PROPRIO_DIM)
    proprio[1:, pads] = 5.0
    proprio[0, pads.start] = 5.0  # one pad only
    ep = TensorDict({("next", "observation", "vision"): vision, ("next", "observation", "proprio"): proprio,
                     ("next", "state", "leg_pose"): torch.cat([true, torch.zeros(3, 4)], -1)}, batch_size=[3])
    out = tracked_tip_error(ep)
    assert out["held_steps"] == 2
    assert out["tracked_tip_error"] == pytest.approx(0.003, abs=1e-6)  # torch's median: the lower middle
    assert out["tracked_tip_error_max"] == pytest.approx(0.004, abs=1e-6)
    proprio[:, pads] = 0.0
    assert tracked_tip_error(ep) == {"tracked_tip_error": None, "tracked_tip_error_max": None, "held_steps": 0}


def test_the_tracked_tip_follows_the_heuristics_leg_within_a_millimetre():
    from torchrl_test.data.heuristics import HeuristicPolicy
    from torchrl_test.evaluation import evaluate_policy, initial_state_list

    for furniture in ("square_table", "stool"):
        (ep,) = evaluate_policy(HeuristicPolicy(furniture), furniture, initial_state_list(furniture, 1, 1234),
                                progress=False)
        assert ep["held_steps"] > 20 and ep["tracked_tip_error_max"] < 2e-3, (furniture, ep)


def test_normalized_return():
    assert normalized_return(6.0, 4.0) == pytest.approx(1.5)  # the paper's ratio for positive returns
    assert normalized_return(-4.0, -8.0) == pytest.approx(1.5)  # half the loss: better than the heuristic
    assert normalized_return(-16.0, -8.0) == pytest.approx(0.0)
    assert normalized_return(-8.0, -8.0) == 1.0
    with pytest.raises(ValueError):
        normalized_return(1.0, 0.0)


def test_mean_ci_by_hand():
    values = [0.0, 1.0, 1.0, 0.0, 1.0]
    mean, half = mean_ci(values)
    sd = math.sqrt(sum((v - 0.6) ** 2 for v in values) / 4)
    assert mean == pytest.approx(0.6)
    assert half == pytest.approx(2.7764451 * sd / math.sqrt(5), rel=1e-6)  # t_{0.975, 4}
    assert mean_ci([3.0]) == (3.0, 0.0)
    with pytest.raises(ValueError):
        mean_ci([])


def test_aggregate_by_hand():
    eps = [{"success": 1.0, "steps": 20.0, "return": -2.0}, {"success": 1.0, "steps": 30.0, "return": -6.0},
           {"success": 0.0, "steps": 80.0, "return": -10.0}]
    agg = aggregate(eps, reference_return=-4.0)
    assert agg["ASR"][0] == pytest.approx(2 / 3) and agg["AS"][0] == pytest.approx(130 / 3)
    # AR per episode: 1 + (R + 4) / 4 = 1.5, 0.5, -0.5
    assert agg["AR"][0] == pytest.approx(0.5)
    assert agg["episodes"] == 3
    # a metric an episode does not define (None: the leg was never held) is averaged over the others
    for e, err in zip(eps, (None, 0.002, 0.004), strict=True):
        e["tracked_tip_error"] = err
    assert aggregate(eps)["tracked_tip_error"][0] == pytest.approx(0.003)


def test_tables(tmp_path):
    eps = {("test", "square_table"): [{"success": 1.0, "steps": 10.0, "return": 2.0, "steps_pick": 4.0}] * 2,
           ("heuristic", "square_table"): [{"success": 1.0, "steps": 60.0, "return": 1.0, "steps_pick": 20.0}] * 2}
    rows = table1_rows(eps, {"square_table": 1.0}, furniture=("square_table",))
    assert [r["method"] for r in rows] == ["TEST (Ours)", "Heuristic Policy"]
    assert rows[0]["AR_square_table"] == pytest.approx(2.0)
    md = markdown_table1(rows, furniture=("square_table",))
    assert "| TEST (Ours) | 2.00 ± 0.00 (± n/a) | 1.00 ± 0.00 (± n/a) | 10.0 ± 0.0 (± n/a) | 1 |" in md
    path = write_csv(rows, tmp_path / "t1.csv")
    read = list(csv.DictReader(open(path)))
    assert read[1]["method"] == "Heuristic Policy" and float(read[1]["AS_square_table"]) == 60.0
    rows2 = table2_rows({0.0: eps[("test", "square_table")], 0.5: eps[("heuristic", "square_table")]}, 1.0)
    assert [r["noise_cm"] for r in rows2] == [0.5, 0.0]
    assert markdown_table2(rows2).splitlines()[2].startswith("| 0.5 | 1.00 ± 0.00")


def test_seed_ci_by_hand():
    mean, half = seed_ci([0.9, 1.0, 0.8])
    sd = math.sqrt(((0.9 - 0.9) ** 2 + (1.0 - 0.9) ** 2 + (0.8 - 0.9) ** 2) / 2)  # 0.1
    assert mean == pytest.approx(0.9)
    assert half == pytest.approx(4.302653 * sd / math.sqrt(3), rel=1e-6)  # t_{0.975, 2}: 0.24841
    assert seed_ci([0.9, 1.0, 0.8], confidence=0.9)[1] == pytest.approx(2.919986 * sd / math.sqrt(3), rel=1e-6)
    mean, half = seed_ci([0.7])
    assert mean == 0.7 and math.isnan(half)  # one seed: its spread is unknown, not zero
    with pytest.raises(ValueError):
        seed_ci([])


def test_t_quantile_without_scipy(monkeypatch):
    exact = {(0.975, 1): 12.706205, (0.975, 2): 4.302653, (0.975, 3): 3.182446, (0.975, 4): 2.776445,
             (0.975, 9): 2.262157, (0.975, 29): 2.045230, (0.95, 2): 2.919986, (0.975, 200): 1.971896}
    for (p, df), value in exact.items():
        assert t_quantile(p, df) == pytest.approx(value, rel=1e-6)
    import builtins

    real_import = builtins.__import__

    def no_scipy(name, *args, **kwargs):
        if name.startswith("scipy"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_scipy)
    for (p, df), value in exact.items():
        assert metrics_module.t_quantile(p, df) == pytest.approx(value, rel=2e-3 if df < 15 else 1e-6), (p, df)
    assert metrics_module.t_quantile(0.975, 2) == pytest.approx(4.302653, rel=1e-6)  # exact for df <= 2
    with pytest.raises(ValueError):
        t_quantile(1.0, 3)


def test_aggregate_seeds_by_hand():
    # seed 0: 2 of 2 successes, steps 20, 30; seed 1: 1 of 2, steps 80, 40; seed 2: 0 of 2 (80, 80)
    eps = {0: [{"success": 1.0, "steps": 20.0, "return": -2.0}, {"success": 1.0, "steps": 30.0, "return": -4.0}],
           1: [{"success": 0.0, "steps": 80.0, "return": -10.0}, {"success": 1.0, "steps": 40.0, "return": -6.0}],
           2: [{"success": 0.0, "steps": 80.0, "return": -12.0}, {"success": 0.0, "steps": 80.0, "return": -14.0}]}
    agg = aggregate_seeds(eps, reference_return=-8.0)
    assert agg["seeds"] == 3 and agg["episodes"] == 6
    # pooled over the 6 episodes, as aggregate() does
    pooled = aggregate([e for g in eps.values() for e in g], reference_return=-8.0)
    for name in ("ASR", "AS", "AR"):
        assert agg[name] == pytest.approx(pooled[name])
    assert agg["ASR"][0] == pytest.approx(0.5)
    # seed level: ASR means 1.0, 0.5, 0.0 -> sd 0.5; AS means 25, 60, 80 -> mean 55
    assert agg["ASR_seed"][0] == pytest.approx(0.5)
    assert agg["ASR_seed"][1] == pytest.approx(4.302653 * 0.5 / math.sqrt(3), rel=1e-6)
    as_sd = math.sqrt(((25 - 55) ** 2 + (60 - 55) ** 2 + (80 - 55) ** 2) / 2)
    assert agg["AS_seed"] == pytest.approx((55.0, 4.302653 * as_sd / math.sqrt(3)), rel=1e-6)
    # AR per seed: 1 + (R + 8) / 8 with R = -3, -8, -13 -> 1.625, 1.0, 0.375
    assert agg["AR_seed"] == pytest.approx((1.0, 4.302653 * 0.625 / math.sqrt(3)), rel=1e-6)
    assert agg["AR"][0] == pytest.approx(1.0)
    one = aggregate_seeds({(0, 1): eps[0]}, reference_return=-8.0)  # an ensemble: one "seed"
    assert one["seeds"] == 1 and one["ASR_seed"][0] == 1.0 and math.isnan(one["ASR_seed"][1])
    assert "AR_seed" not in aggregate_seeds(eps)
    with pytest.raises(ValueError):
        aggregate_seeds({0: []})


def test_return_steps_correlation_by_hand():
    table = [{"return": 4.0, "steps": 10.0}, {"return": 2.0, "steps": 20.0}, {"return": 3.0, "steps": 30.0}]
    stool = [{"return": -1.0, "steps": 80.0}, {"return": 1.0, "steps": 60.0}]
    out = return_steps_correlation({"square_table": table, "stool": stool})
    # square table: returns 4, 2, 3 (mean 3), steps 10, 20, 30 (mean 20): r = -10 / sqrt(2 * 200)
    assert out["square_table"]["r"] == pytest.approx(-0.5) and out["square_table"]["episodes"] == 3
    assert out["stool"] == {"r": pytest.approx(-1.0), "episodes": 2}
    returns, steps = [4.0, 2.0, 3.0, -1.0, 1.0], [10.0, 20.0, 30.0, 80.0, 60.0]
    mr, ms = sum(returns) / 5, sum(steps) / 5
    r = sum((a - mr) * (b - ms) for a, b in zip(returns, steps, strict=True)) / math.sqrt(
        sum((a - mr) ** 2 for a in returns) * sum((b - ms) ** 2 for b in steps))
    assert out["pooled"] == {"r": pytest.approx(r), "episodes": 5}
    assert r == pytest.approx(-210 / math.sqrt(14.8 * 3400)) == pytest.approx(-0.93616, abs=1e-5)
    single = return_steps_correlation({"stool": stool[:1], "flat": [{"return": 1.0, "steps": 5.0}] * 3})
    assert math.isnan(single["stool"]["r"]) and math.isnan(single["flat"]["r"])
