"""The evaluation harness: a policy's env (its transforms, the cell's own observations kept), skill
handoffs, the rollout evaluator of the training hook."""

import pytest
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.transforms import Compose

from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs.observations import PROPRIO_DIM, VISION_DIM
from torchrl_test.evaluation import (
    MAX_STEPS,
    RAW_OBSERVATION_KEY,
    evaluate_policy,
    evaluate_skill,
    initial_state_list,
    make_eval_env,
    rollout_evaluator,
)
from torchrl_test.methods import load_policy, train_method
from torchrl_test.modules import HierarchicalPolicy
from torchrl_test.skills import Skill
from torchrl_test.trainers import EvaluationHook
from torchrl_test.transforms import DatasetNorm, HoleFrame

#: Observations a tenth of the cell's and shifted: far from the cell's own values.
SCALED = {m: {"loc": torch.full((d,), 0.5), "scale": torch.full((d,), 10.0)}
          for m, d in (("proprio", PROPRIO_DIM), ("vision", VISION_DIM))}


@pytest.fixture(scope="module")
def lstm_policy_path(tmp_path_factory):
    config = {"data": {"context_length": 4, "batch_size": 4}, "train": {"num_batches": 1},
              "models": {"lstm_gmm": {"hidden_size": 16}}}
    return train_method("lstm_gmm", synthetic_trajectories(4, seed=0), tmp_path_factory.mktemp("l") / "l.pt", config)


def test_a_policys_env_applies_its_transforms_and_keeps_the_cells_observations():
    transform = Compose(HoleFrame("hole"), DatasetNorm(SCALED))
    env = make_eval_env("square_table", transform=transform, seed=0)
    assert env.transform[-1] is not transform[-1]  # a copy: the policy's own stays as it is
    td = env.reset()
    for _ in range(2):
        raw = td.get(RAW_OBSERVATION_KEY)
        expected = transform[-1](HoleFrame("hole")(td.select(RAW_OBSERVATION_KEY).rename_key_(
            RAW_OBSERVATION_KEY, "observation")))
        for m in ("proprio", "vision"):
            torch.testing.assert_close(td["observation", m], expected["observation", m])
        torch.testing.assert_close(td["observation", "tactile"], raw["tactile"])
        assert td["frame_rotation"].shape == (4,)
        td = env.rand_step(td)["next"]
    env.close()
    plain = make_eval_env("square_table", seed=0).reset()
    assert RAW_OBSERVATION_KEY not in plain.keys() and "frame_rotation" not in plain.keys()


def test_the_metrics_read_the_cells_own_observations_behind_a_policys_transforms():
    # The heuristic acts from the cell's observations; with transforms in its env, the tracked
    # tip's error is still that of the cell's estimate (the same episode as without them).
    states = initial_state_list("square_table", 1, 1234)
    (plain,) = evaluate_policy(HeuristicPolicy("square_table"), "square_table", states, progress=False)
    heuristic = HeuristicPolicy("square_table", observation_key=RAW_OBSERVATION_KEY)
    heuristic.env_transform = Compose(HoleFrame("world"), DatasetNorm(SCALED))
    (wrapped,) = evaluate_policy(heuristic, "square_table", states, progress=False)
    assert wrapped["held_steps"] == plain["held_steps"] > 20
    assert plain["tracked_tip_error_max"] < 2e-3
    assert wrapped["tracked_tip_error_max"] == pytest.approx(plain["tracked_tip_error_max"])
    assert wrapped["return"] == pytest.approx(plain["return"])


def test_rollout_evaluator_plugs_into_the_evaluation_hook(lstm_policy_path):
    policy = load_policy(lstm_policy_path)
    evaluate = rollout_evaluator(policy, num_episodes=1)
    first = evaluate()
    assert first["steps"] == MAX_STEPS and first["success"] == 0.0
    logged = EvaluationHook(evaluate, interval=1)()
    assert logged["eval/return"] == pytest.approx(first["return"])  # same states, deterministic policy


class ScriptedActor(TensorDictModuleBase):
    """A window actor writing a constant action and STM logits."""

    in_keys = [("observation", "proprio")]
    out_keys = ["action", "skill_logits"]

    def forward(self, td):
        b, h = td.batch_size
        td.set("action", torch.zeros(b, h, 7))
        td.set("skill_logits", torch.zeros(b, h, 5))
        return td


def test_evaluate_skill_hands_over_at_the_skills_start(lstm_policy_path):
    states = initial_state_list("square_table", 3, seed=7)
    taker = evaluate_skill(HeuristicPolicy("square_table"), Skill.REACH, "square_table", states)
    assert all(r["handed_over"] for r in taker) and sum(r["completed"] for r in taker) >= 2

    class Still(TensorDictModuleBase):  # never moves: never reaches
        in_keys, out_keys = [], ["action"]

        def forward(self, td):
            td.set("action", torch.zeros(7))
            return td

    still = evaluate_skill(Still(), Skill.REACH, "square_table", states, budget=4)
    assert not any(r["completed"] for r in still) and all(r["steps"] == 4 for r in still)
    with pytest.raises(ValueError, match="budget"):
        evaluate_skill(Still(), Skill.REACH, "square_table", states, budget=0)
    # A hierarchical policy handed the first skill at the first step (before any window exists).
    hierarchical = HierarchicalPolicy(ScriptedActor(), context_length=3, target_return=5.0,
                                      observation_keys=[("observation", "proprio")])
    first = evaluate_skill(hierarchical, Skill.PICK, "square_table", states[:1], budget=2)
    assert first[0]["handed_over"] and first[0]["steps"] == 2
    # A trained policy, in its transformed env, takes over from the heuristic in the cell's units.
    loaded = evaluate_skill(load_policy(lstm_policy_path), Skill.REACH, "square_table", states[:1], budget=2)
    assert loaded[0]["handed_over"] and loaded[0]["steps"] == 2
