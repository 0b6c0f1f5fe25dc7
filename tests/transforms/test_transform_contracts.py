"""TorchRL's transform contract, run on every transform of the package.

A port of the base checks TorchRL runs on each of its own transforms (``TransformBase`` in
``pytorch/rl``'s ``test/transforms/_transforms_common.py``): the env checks (single env, serial
and parallel envs of transformed envs, a transformed serial / parallel env:
:func:`~torchrl.envs.utils.check_env_specs` on each), the transform without an env, inside a
:class:`~torchrl.envs.Compose`, inside a model, on a replay buffer (``rb.append_transform``) and
its inverse. A transform that must refuse an env (it relabels whole trajectories, like TorchRL's
:class:`~torchrl.envs.Reward2GoTransform`) is checked for refusing it, as TorchRL checks
``Reward2GoTransform``; a check that does not apply to a transform is skipped with the reason.

The envs are tiny custom :class:`~torchrl.envs.EnvBase` subclasses (no simulator): a point moving
towards a goal for the rewards, and a stand-in with the cell's observation layout for the frame,
the standardization and the skill labels.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import (
    Bounded,
    Categorical,
    Composite,
    LazyTensorStorage,
    SliceSampler,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import Compose, EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_test.data.samplers import ContextWindowSampler
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.envs.observations import PROPRIO_DIM, VISION, VISION_DIM
from torchrl_test.transforms import (
    ConstantSkill,
    DatasetNorm,
    GoalConditionedReward,
    HindsightRelabel,
    HoleFrame,
)
from torchrl_test.transforms.relabel import suffix_sum

R_PENALTY, ALPHA, TOL = 0.1, 5.0, 0.05


def l2(s, g, z):
    return (s - g).norm(dim=-1)


# -- cheap envs -------------------------------------------------------------------------------


class PointGoalEnv(EnvBase):
    """A point moving by its action towards a fixed goal, with a skill label (the cell's keys)."""

    def __init__(self, skill: bool = True, achieved_key="achieved", goal_key="goal"):
        super().__init__(batch_size=torch.Size([]))
        self.skill, self.achieved_key, self.goal_key = skill, achieved_key, goal_key
        obs = {"state": Composite(achieved=Unbounded(shape=(2,)))} if achieved_key == "achieved" else {
            achieved_key: Unbounded(shape=(2,))}
        obs[goal_key] = Unbounded(shape=(2,))
        if skill:
            obs["skill"] = Categorical(5, shape=(), dtype=torch.int64)
        self.observation_spec = Composite(**obs)
        self.action_spec = Bounded(-1.0, 1.0, shape=(2,))
        self.reward_spec = Unbounded(shape=(1,))

    def _achieved(self, td):
        return td["state", "achieved"] if self.achieved_key == "achieved" else td[self.achieved_key]

    def _obs(self, achieved, goal, skill):
        out = {"state": {"achieved": achieved}} if self.achieved_key == "achieved" else {self.achieved_key: achieved}
        out[self.goal_key] = goal
        if self.skill:
            out["skill"] = skill
        return out

    def _reset(self, tensordict=None):
        return TensorDict(self._obs(torch.zeros(2), torch.tensor([0.3, 0.0]), torch.tensor(1)), batch_size=[])

    def _step(self, tensordict):
        achieved = self._achieved(tensordict) + 0.1 * tensordict["action"]
        out = self._obs(achieved, tensordict[self.goal_key], tensordict.get("skill", None))
        out.update(reward=torch.zeros(1), done=torch.zeros(1, dtype=torch.bool),
                   terminated=torch.zeros(1, dtype=torch.bool))
        return TensorDict(out, batch_size=[])

    def _set_seed(self, seed):
        return seed


def _vision(n=()):
    v = torch.randn(*n, VISION_DIM) * 0.1
    v[..., VISION.slice("hole_quat")] = torch.tensor([0.9962, 0.0, 0.0872, 0.0])  # a 10 degree tilt
    return v


class CellLikeEnv(EnvBase):
    """The cell's observation layout (proprio, vision), its 7-D action and the skill label; random dynamics."""

    def __init__(self):
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(
            observation=Composite(proprio=Unbounded(shape=(PROPRIO_DIM,)), vision=Unbounded(shape=(VISION_DIM,))),
            skill=Categorical(5, shape=(), dtype=torch.int64),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))

    def _obs(self, skill):
        return {"observation": {"proprio": torch.randn(PROPRIO_DIM), "vision": _vision()}, "skill": skill}

    def _reset(self, tensordict=None):
        return TensorDict(self._obs(torch.tensor(0)), batch_size=[])

    def _step(self, tensordict):
        out = self._obs(torch.tensor(1))
        out.update(reward=tensordict["action"][:1].clone(), done=torch.zeros(1, dtype=torch.bool),
                   terminated=torch.zeros(1, dtype=torch.bool))
        return TensorDict(out, batch_size=[])

    def _set_seed(self, seed):
        return seed


# -- the transforms and what each must do on data ------------------------------------------------


def _cell_steps(n=12, seed=0):
    gen = torch.Generator().manual_seed(seed)
    obs = lambda: {"proprio": torch.randn(n, PROPRIO_DIM, generator=gen), "vision": _vision((n,))}  # noqa: E731
    return TensorDict({"observation": obs(), "next": {"observation": obs()}, "skill": torch.arange(n) % 5,
                       "next_skill": (torch.arange(n) + 1) % 5,
                       "action": torch.rand(n, 7, generator=gen) - 0.5}, [n])


def _point_steps(n=10, seed=0, achieved_key=("next", "state", "achieved"), goal_key="goal", skill=True):
    gen = torch.Generator().manual_seed(seed)
    td = TensorDict({goal_key: torch.randn(n, 2, generator=gen), "next": {"reward": torch.zeros(n, 1)}}, [n])
    td.set(achieved_key, td[goal_key] + torch.randn(n, 2, generator=gen) * torch.tensor([0.01, 1.0])[torch.arange(n) % 2, None])
    if skill:
        td.set("skill", torch.arange(n) % 5)
    return td


def _check_reward(achieved_key=("next", "state", "achieved"), goal_key="goal", reward_key=("next", "reward")):
    def check(data, out):
        d = (out[achieved_key] - out[goal_key]).norm(dim=-1)
        torch.testing.assert_close(out[reward_key].squeeze(-1), -R_PENALTY - d + ALPHA * (d <= TOL))
        assert (out[reward_key] > 0).any() and (out[reward_key] < 0).any()
    return check


_NORM_STATS = {"proprio": {"loc": torch.full((PROPRIO_DIM,), 0.5), "scale": torch.full((PROPRIO_DIM,), 2.0)}}
_ACTION_STATS = {"loc": torch.full((7,), 0.1), "scale": torch.full((7,), 0.5)}


def _check_norm(data, out):
    torch.testing.assert_close(out["observation", "proprio"], (data["observation", "proprio"] - 0.5) / 2.0)
    torch.testing.assert_close(out["next", "observation", "proprio"], (data["next", "observation", "proprio"] - 0.5) / 2.0)
    torch.testing.assert_close(out["action"], (data["action"] - 0.1) / 0.5)


def _check_frame(data, out):
    assert out["frame_rotation"].shape == (*data.shape, 4)
    assert not torch.allclose(out["observation", "vision"], data["observation", "vision"])
    back = HoleFrame("hole").inv(out.clone())
    torch.testing.assert_close(back["action"], data["action"], atol=1e-5, rtol=0)


def _check_constant(data, out):
    assert (out["skill"] == 2).all() and (out["next_skill"] == 2).all()


def _windows(seed=0):
    data = synthetic_trajectories(num_episodes=3, seed=seed)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), sampler=ContextWindowSampler(4),
                                batch_size=8 * 4, generator=torch.Generator().manual_seed(seed))
    rb.extend(data)
    return rb.sample()


def _check_windows(data, out):
    mask = out["mask"]
    assert (out["goal"] == out["goal"][:, -1:]).all()  # one goal per window
    reward = out["next", "reward"].squeeze(-1)
    assert (reward[~mask] == 0).all() and (reward[mask] != 0).all()
    torch.testing.assert_close(out["return_to_go"].squeeze(-1), suffix_sum(torch.where(mask, reward, 0.0), 1) * mask)


@dataclasses.dataclass
class Case:
    make: Callable[[], object]
    data: Callable[[], TensorDictBase]
    check: Callable[[TensorDictBase, TensorDictBase], None]
    env: Callable[[], EnvBase] | None = None
    env_refused: str | None = None  # the message a refused env raises
    env_skip: str | None = None
    inverse: Callable[[object], None] | None = None
    inverse_skip: str | None = None
    rb: Callable[[object], None] | None = None


def _reward_inverse(make, data, check):
    def inverse(_):
        src = data()
        del src["next", "reward"]
        out = make().inv(src)  # replay-buffer semantics: inv (extend) writes the reward
        check(src, out)
    return inverse


def _reward_rb(make, data, check):
    def rb_check(t):
        stored = data()
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(stored.shape[0]), batch_size=6)
        rb.append_transform(t)
        rb.extend(stored)  # inv writes the rewards into the storage (on a copy of the input)
        check(stored, rb.storage[:])
        check(stored, rb.sample())
    return rb_check


def _relabel_rb(t):
    data = synthetic_trajectories(num_episodes=3, seed=0)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]),
                                sampler=SliceSampler(slice_len=8, traj_key="segment"), batch_size=64)
    t.slice_len = 8  # the buffer runs its transforms before attaching the sampler's info: give the slice length
    rb.append_transform(t)
    rb.extend(data)
    batch = rb.sample()
    assert batch.shape == (64,)
    slices = batch.reshape(8, 8)
    # every step of TorchRL's slices is real: none is dropped as padding
    reward = slices["next", "reward"].squeeze(-1)
    assert (reward != 0).all(), f"{int((reward == 0).sum())} of 64 steps got reward 0"
    assert (slices["goal"] == slices["goal"][:, :1]).all()  # one goal per slice
    torch.testing.assert_close(slices["return_to_go"].squeeze(-1), suffix_sum(reward, 1))


def _relabel_inverse(_):
    data = synthetic_trajectories(num_episodes=1, seed=0)
    assert (HindsightRelabel(seed=0).inv(data.clone()) == data).all()  # sample mode: extend stores as is
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(3 * data.shape[0]))
    rb.append_transform(HindsightRelabel(mode="augment", num_copies=2, seed=0))
    rb.extend(data)
    assert len(rb) == 3 * data.shape[0]


def _frame_inverse(_):
    data = _cell_steps()
    t = HoleFrame("hole")
    out = t(data.clone())
    torch.testing.assert_close(t.inv(out)["action"], data["action"], atol=1e-5, rtol=0)


def _norm_inverse(_):
    data = _cell_steps()
    t = DatasetNorm(_NORM_STATS, _ACTION_STATS)
    torch.testing.assert_close(t.inv(t(data.clone()))["action"], data["action"])


def _sample_rb(check, data):
    def rb_check(t):
        stored = data()
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(stored.shape[0]), batch_size=5)
        rb.append_transform(t)
        rb.extend(stored)
        sample = rb.sample()
        check(stored[sample["index"]], sample)  # a sample is the transform of the data
        assert (rb.storage[:].exclude("index") == stored).all()  # extend stores the data as they are
    return rb_check


_SKILL_FREE = dict(achieved_key=("next", "achieved_goal"), goal_key="desired_goal", skill_key=None)

CASES = {
    "GoalConditionedReward": Case(
        make=lambda: GoalConditionedReward(R_PENALTY, ALPHA, TOL, distance_fn=l2),
        data=_point_steps, check=_check_reward(), env=PointGoalEnv,
    ),
    "GoalConditionedReward-skillfree": Case(
        make=lambda: GoalConditionedReward(R_PENALTY, ALPHA, TOL, **_SKILL_FREE),
        data=lambda: _point_steps(achieved_key=("next", "achieved_goal"), goal_key="desired_goal", skill=False),
        check=_check_reward(("next", "achieved_goal"), "desired_goal"),
        env=lambda: PointGoalEnv(skill=False, achieved_key="achieved_goal", goal_key="desired_goal"),
    ),
    "HindsightRelabel": Case(
        make=lambda: HindsightRelabel("future", 1.0, seed=0, r_penalty=R_PENALTY, alpha=ALPHA), data=_windows,
        check=_check_windows,
        env_refused="cannot be appended to an env", inverse=_relabel_inverse, rb=_relabel_rb,
    ),
    "HoleFrame-hole": Case(make=lambda: HoleFrame("hole"), data=_cell_steps, check=_check_frame, env=CellLikeEnv,
                           inverse=_frame_inverse),
    "HoleFrame-skill": Case(make=lambda: HoleFrame("skill"), data=_cell_steps, check=None, env=CellLikeEnv,
                            inverse=_frame_inverse),
    "DatasetNorm": Case(make=lambda: DatasetNorm(_NORM_STATS, _ACTION_STATS), data=_cell_steps, check=_check_norm,
                        env=CellLikeEnv, inverse=_norm_inverse),
    "ConstantSkill": Case(make=lambda: ConstantSkill(2), data=_cell_steps, check=_check_constant, env=CellLikeEnv,
                          env_refused="cannot be appended to an env", inverse_skip="ConstantSkill has no inverse (no in_keys_inv): nothing to check"),
}
CASES["GoalConditionedReward"].inverse = _reward_inverse(CASES["GoalConditionedReward"].make, _point_steps,
                                                         _check_reward())
CASES["GoalConditionedReward"].rb = _reward_rb(CASES["GoalConditionedReward"].make, _point_steps, _check_reward())
CASES["GoalConditionedReward-skillfree"].inverse = _reward_inverse(
    CASES["GoalConditionedReward-skillfree"].make, CASES["GoalConditionedReward-skillfree"].data,
    _check_reward(("next", "achieved_goal"), "desired_goal"))
CASES["GoalConditionedReward-skillfree"].rb = _reward_rb(
    CASES["GoalConditionedReward-skillfree"].make, CASES["GoalConditionedReward-skillfree"].data,
    _check_reward(("next", "achieved_goal"), "desired_goal"))
CASES["ConstantSkill"].rb = _sample_rb(CASES["ConstantSkill"].check, CASES["ConstantSkill"].data)


def _inverse_rb(check, data):
    """TorchRL's convention for a transform with an inverse on a replay buffer: ``extend`` maps
    the written actions (the policy's, as an env with the transform takes them) through ``inv``
    (the ``in_keys_inv``; observations are stored as written), ``sample`` gives the transform
    of the stored data."""
    def rb_check(t):
        raw = data()
        transformed = t(raw.clone())
        written = raw.clone()
        written.set("action", transformed["action"])  # the policy's action, with its frame's rotation
        if "frame_rotation" in transformed.keys():
            written.set("frame_rotation", transformed["frame_rotation"])
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(raw.shape[0]), batch_size=5)
        rb.append_transform(t)
        rb.extend(written)
        torch.testing.assert_close(rb.storage[:]["action"], raw["action"].clamp(-1, 1), atol=1e-5, rtol=0)
        sample = rb.sample()
        check(raw[sample["index"]], sample)
    return rb_check


for _name in ("HoleFrame-hole", "DatasetNorm"):
    CASES[_name].rb = _inverse_rb(CASES[_name].check, CASES[_name].data)


def _check_skill_frame(data, out):
    # the pick (skill 0) stays in the world's frame, every other skill is read in the hole's
    pick = data["skill"] == 0
    torch.testing.assert_close(out["observation", "vision"][pick], data["observation", "vision"][pick])
    assert not torch.allclose(out["observation", "vision"][~pick], data["observation", "vision"][~pick])
    torch.testing.assert_close(HoleFrame("skill").inv(out.clone())["action"], data["action"], atol=1e-5, rtol=0)


CASES["HoleFrame-skill"].check = _check_skill_frame
CASES["HoleFrame-skill"].rb = _inverse_rb(_check_skill_frame, _cell_steps)

NAMES = list(CASES)

#: Contract failures of transforms outside this change, recorded rather than hidden (strict xfail:
#: a fix turns them into an XPASS, which fails, so the mark is then removed).
KNOWN_FAILURES: dict = {}


def _known_failure(check: str, name: str):
    reason = KNOWN_FAILURES.get((check, name))
    if reason is not None:
        return pytest.mark.xfail(reason=reason, strict=True)
    return None


# -- the checks -------------------------------------------------------------------------------


def _env_check(case: Case, build: Callable[[], EnvBase]):
    if case.env_skip:
        pytest.skip(case.env_skip)
    if case.env_refused:
        with pytest.raises(ValueError, match=case.env_refused):
            env = build()
            check_env_specs(env)
        return
    env = build()
    try:
        check_env_specs(env)
        rollout = env.rollout(3, break_when_any_done=False)
        assert rollout.shape[-1] == 3
    finally:
        if not env.is_closed:
            env.close()


@pytest.mark.parametrize("name", NAMES)
class TestTransformContract:
    """TorchRL's ``TransformBase`` checks for each transform of the package."""

    def test_single_trans_env_check(self, name):
        case = CASES[name]
        _env_check(case, lambda: TransformedEnv(case.env() if case.env else CellLikeEnv(), case.make()))

    def test_serial_trans_env_check(self, name):
        case = CASES[name]

        def make_env():
            return TransformedEnv(case.env() if case.env else CellLikeEnv(), case.make())

        _env_check(case, lambda: SerialEnv(2, make_env))

    def test_parallel_trans_env_check(self, name):
        case = CASES[name]

        def make_env():
            return TransformedEnv(case.env() if case.env else CellLikeEnv(), case.make())

        _env_check(case, lambda: ParallelEnv(2, make_env, mp_start_method="fork"))

    def test_trans_serial_env_check(self, name):
        case = CASES[name]
        _env_check(case, lambda: TransformedEnv(SerialEnv(2, case.env or CellLikeEnv), case.make()))

    def test_trans_parallel_env_check(self, name):
        case = CASES[name]
        _env_check(case, lambda: TransformedEnv(ParallelEnv(2, case.env or CellLikeEnv, mp_start_method="fork"),
                                                case.make()))

    def test_transform_no_env(self, name):
        case = CASES[name]
        data = case.data()
        case.check(data, case.make()(data.clone()))

    def test_transform_compose(self, name):
        case = CASES[name]
        data = case.data()
        case.check(data, Compose(case.make())(data.clone()))

    def test_transform_model(self, name):
        case = CASES[name]
        data = case.data()
        model = nn.Sequential(case.make(), nn.Identity())
        case.check(data, model(data.clone()))

    def test_transform_rb(self, name, request):
        case = CASES[name]
        mark = _known_failure("test_transform_rb", name)
        if mark is not None:
            request.applymarker(mark)
        case.rb(case.make())

    def test_transform_inverse(self, name):
        case = CASES[name]
        if case.inverse_skip:
            pytest.skip(case.inverse_skip)
        case.inverse(case.make())
