"""HierarchicalPolicy: skill switching exactly at skill_done, reward-to-go, windows, batching, the cell,
the env transform it acts on."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from torchrl_test.evaluation import make_eval_env
from torchrl_test.modules import SKILL_CHAIN, HierarchicalPolicy
from torchrl_test.skills import Skill

OBS = [("observation", "proprio")]


class ScriptedActor(TensorDictModuleBase):
    """Writes action = skill token / 10 + timestep / 100 at every position and STM logits favouring
    ``next_skill``, then ``runner_up``."""

    def __init__(self, next_skill=3, runner_up=4):
        super().__init__()
        self.in_keys = [*OBS, "return_to_go", "skill", "action", "timestep", "mask"]
        self.out_keys = ["action", "skill_logits"]
        self.next_skill, self.runner_up = next_skill, runner_up
        self.seen = []

    def forward(self, td):
        self.seen.append(td.clone())
        b, h = td.batch_size
        value = td["skill"].float() / 10 + td["timestep"].float() / 100
        td.set("action", value.unsqueeze(-1).expand(b, h, 7).clone())
        logits = torch.zeros(b, h, 5)
        logits[..., self.runner_up] = 1.0
        logits[..., self.next_skill] = 2.0
        td.set("skill_logits", logits)
        return td


def _step(t, done=False, reward_sum=0.0, batch=None, proprio=None):
    shape = [] if batch is None else [batch]
    done = torch.as_tensor(done).reshape(*shape, 1) if batch else torch.tensor([done])
    return TensorDict({
        ("observation", "proprio"): proprio if proprio is not None else torch.full((*shape, 16), float(t)),
        "timestep": torch.full(shape, t, dtype=torch.long),
        "skill_done": done.bool(),
        "episode_reward": torch.as_tensor(reward_sum, dtype=torch.float32).reshape(*shape, 1),
    }, batch_size=shape)


def test_switches_exactly_at_skill_done_and_never_back_into_the_skill_that_ended():
    actor = ScriptedActor(next_skill=3, runner_up=4)
    policy = HierarchicalPolicy(actor, context_length=4, target_return=10.0, observation_keys=OBS)
    done_at = {3, 7}
    skills, actions = [], []
    for t in range(10):
        out = policy(_step(t, done=t in done_at))
        skills.append(int(out["skill"]))
        actions.append(float(out["action"][0]))
    # PICK until the first skill_done, then the STM's argmax (3), at exactly those steps; when 3
    # itself terminates, the argmax over the other skills (4): a terminated skill is not re-entered.
    assert skills == [0, 0, 0, 3, 3, 3, 3, 4, 4, 4]
    # the action of the switching step is conditioned on the new skill (second pass)
    assert actions[3] == pytest.approx(0.33) and actions[2] == pytest.approx(0.02)


def test_skill_done_at_reset_does_not_switch():
    policy = HierarchicalPolicy(ScriptedActor(), context_length=3, target_return=1.0, observation_keys=OBS)
    assert int(policy(_step(0, done=True))["skill"]) == int(Skill.PICK)


def test_chain_source_follows_the_canonical_order():
    policy = HierarchicalPolicy(ScriptedActor(), context_length=3, target_return=1.0, observation_keys=OBS,
                                skill_source="chain", condition_on_skill=False)
    skills = []
    for t in range(7):
        out = policy(_step(t, done=t in (1, 2, 3, 4, 5)))
        skills.append(int(out["skill"]))
    z = Skill.PICK
    expected = [int(z)]
    for t in range(1, 7):
        if t in (1, 2, 3, 4, 5):
            z = SKILL_CHAIN[z]
        expected.append(int(z))
    assert skills == expected
    # condition_on_skill=False: the network only ever saw the constant skill token
    assert all(bool((w["skill"] == 0).all()) for w in policy.actor.seen)


def test_reward_to_go_update():
    actor = ScriptedActor()
    policy = HierarchicalPolicy(actor, context_length=5, target_return=3.0, observation_keys=OBS)
    rewards = [2.0, -1.0, 5.0, 0.5]  # r_1..r_4
    sums = [0.0]
    for r in rewards:
        sums.append(sums[-1] + r)
    got = []
    for t, s in enumerate(sums):
        out = policy(_step(t, reward_sum=s))
        got.append(float(out["return_to_go"]))
    expected = [3.0]
    for r in rewards:
        expected.append(expected[-1] - r)
    assert got == pytest.approx(expected)  # [3, 1, 2, -3, -3.5]: returns of any sign
    # the window the actor saw at the last step holds the whole R history, oldest first
    assert actor.seen[-1]["return_to_go"][0, :, 0].tolist() == pytest.approx(expected)


def test_reward_to_go_restarts_at_each_skills_target_on_a_switch():
    targets = [10.0, 20.0, 30.0, 40.0, 50.0]
    actor = ScriptedActor()
    policy = HierarchicalPolicy(actor, context_length=4, target_return=targets, observation_keys=OBS,
                                skill_source="chain")
    got = [float(policy(_step(0, reward_sum=0.0))["return_to_go"])]
    got.append(float(policy(_step(1, reward_sum=-2.0))["return_to_go"]))  # pick goes on: 10 - (-2)
    out = policy(_step(2, done=True, reward_sum=-3.0))  # pick ends: the reach starts at its own R_0
    got.append(float(out["return_to_go"]))
    got.append(float(policy(_step(3, reward_sum=-4.5))["return_to_go"]))
    assert int(out["skill"]) == 1 and got == pytest.approx([10.0, 12.0, 20.0, 21.5])
    assert actor.seen[-1]["return_to_go"][0, :, 0].tolist() == pytest.approx(got)
    assert policy.target_return.tolist() == targets


def test_held_return_never_moves_off_the_skills_target():
    policy = HierarchicalPolicy(ScriptedActor(), context_length=4, target_return=[10.0, 20.0, 30.0, 40.0, 50.0],
                                observation_keys=OBS, skill_source="chain", hold_return=True)
    got = [float(policy(_step(t, reward_sum=-2.0 * t, done=t == 2))["return_to_go"]) for t in range(4)]
    assert got == [10.0, 10.0, 20.0, 20.0]
    with pytest.raises(ValueError, match="one per skill"):
        HierarchicalPolicy(ScriptedActor(), context_length=4, target_return=[1.0, 2.0], observation_keys=OBS)
    with pytest.raises(ValueError, match="finite"):
        HierarchicalPolicy(ScriptedActor(), context_length=4, target_return=float("nan"), observation_keys=OBS)


def test_window_is_left_padded_and_reset_at_timestep_zero():
    actor = ScriptedActor()
    policy = HierarchicalPolicy(actor, context_length=3, target_return=1.0, observation_keys=OBS)
    for t in range(4):
        policy(_step(t))
    last = actor.seen[-1]
    assert last["mask"][0].tolist() == [True, True, True]
    assert last["observation", "proprio"][0, :, 0].tolist() == [1.0, 2.0, 3.0]
    assert last["timestep"][0].tolist() == [1, 2, 3]
    # the actions taken at steps 1 and 2 were written back; the current one is a placeholder
    assert last["action"][0, :, 0].tolist() == pytest.approx([0.01, 0.02, 0.0])
    policy(_step(0))
    first = actor.seen[-1]
    assert first["mask"][0].tolist() == [False, False, True]
    assert first["observation", "proprio"][0, -1, 0] == 0.0


def test_batched_rows_switch_independently():
    actor = ScriptedActor(next_skill=2)
    policy = HierarchicalPolicy(actor, context_length=3, target_return=1.0, observation_keys=OBS)
    policy(_step(0, batch=2, done=[False, False], reward_sum=[0.0, 0.0]))
    out = policy(_step(1, batch=2, done=[True, False], reward_sum=[1.0, -1.0]))
    assert out["skill"].tolist() == [2, 0]
    assert out["return_to_go"][:, 0].tolist() == pytest.approx([1.0, 2.0])  # row 0 switched: a new segment's R_0
    assert out["action"][:, 0].tolist() == pytest.approx([0.21, 0.01])


def test_missing_reward_sum_is_a_clear_error():
    policy = HierarchicalPolicy(ScriptedActor(), context_length=3, target_return=1.0, observation_keys=OBS)
    td = _step(0).exclude("episode_reward")
    with pytest.raises(KeyError, match="RewardSum"):
        policy(td)


def test_bad_arguments():
    with pytest.raises(ValueError, match="skill_source"):
        HierarchicalPolicy(ScriptedActor(), context_length=3, target_return=1.0, observation_keys=OBS,
                           skill_source="oracle")
    with pytest.raises(ValueError, match="context_length"):
        HierarchicalPolicy(ScriptedActor(), context_length=0, target_return=1.0, observation_keys=OBS)


def test_rollout_in_the_cell_never_reads_the_state():
    from torchrl_test.data.synthetic import synthetic_trajectories
    from torchrl_test.modules import TESTModel

    model = TESTModel.from_example(synthetic_trajectories(1, seed=0)[:4], embed_dim=16, num_layers=1, num_heads=2,
                                   context_length=4, seed=0)
    policy = HierarchicalPolicy(model.make_actor(), context_length=4, target_return=5.0)
    assert not any(isinstance(k, tuple) and k[0] == "state" for k in policy.in_keys)
    env = make_eval_env("square_table", seed=0)
    td = env.reset()
    for _ in range(3):
        td = env.step(policy(td.exclude("state")))
        td = td["next"].clone()
    assert td["timestep"] == 3


def test_batched_over_serial_envs():
    from torchrl.envs import SerialEnv

    from torchrl_test.data.synthetic import synthetic_trajectories
    from torchrl_test.modules import TESTModel

    model = TESTModel.from_example(synthetic_trajectories(1, seed=0)[:4], embed_dim=16, num_layers=1, num_heads=2,
                                   context_length=4, seed=0)
    policy = HierarchicalPolicy(model.make_actor(), context_length=4, target_return=5.0)
    env = SerialEnv(2, lambda: make_eval_env("square_table", seed=0))
    rollout = env.rollout(3, policy)
    env.close()
    assert rollout.batch_size == torch.Size([2, 3])
    assert rollout["skill"].shape == (2, 3)


def test_in_a_torchrl_collector():
    from torchrl.collectors import Collector

    from torchrl_test.data.synthetic import synthetic_trajectories
    from torchrl_test.modules import TESTModel

    model = TESTModel.from_example(synthetic_trajectories(1, seed=0)[:4], embed_dim=16, num_layers=1, num_heads=2,
                                   context_length=4, seed=0)
    policy = HierarchicalPolicy(model.make_actor(), context_length=4, target_return=5.0)
    collector = Collector(lambda: make_eval_env("square_table", seed=0), policy, frames_per_batch=4,
                                  total_frames=8, auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[1]["next", "timestep"][-1] == 8
    assert batches[1]["return_to_go"].shape[-1] == 1


def test_record_executed_and_set_skill_put_another_controllers_step_into_the_window():
    actor = ScriptedActor()
    policy = HierarchicalPolicy(actor, context_length=3, target_return=5.0, observation_keys=OBS)
    policy(_step(0))
    policy.record_executed(torch.full((7,), 0.25), torch.tensor(int(Skill.REACH)))
    assert int(policy.current_skill) == int(Skill.REACH)
    policy.set_skill(int(Skill.INSERT))
    policy(_step(1))
    window = actor.seen[-1]
    assert torch.equal(window["action"][0, -2], torch.full((7,), 0.25))  # the executed action, not its own
    assert int(window["skill"][0, -2]) == int(Skill.REACH) and int(window["skill"][0, -1]) == int(Skill.INSERT)
    with pytest.raises(ValueError, match="unknown skill"):
        policy.set_skill(9)


def test_the_action_is_the_actors_own_unclamped():
    # Actions of a standardized policy are in standard deviations: the policy leaves them as they
    # are, the env's inverse transform turns them into the cell's units (which the cell clips).
    class Far(ScriptedActor):
        def forward(self, td):
            td = super().forward(td)
            td.set("action", td["action"] + 2.5)
            return td

    actor = Far()
    policy = HierarchicalPolicy(actor, context_length=3, target_return=1.0, observation_keys=OBS)
    out = policy(_step(1))
    assert float(out["action"][0]) == pytest.approx(2.51)  # the scripted 0.01 of timestep 1, plus 2.5
    policy(_step(2))
    assert float(actor.seen[-1]["action"][0, -2, 0]) == pytest.approx(2.51)  # the window holds what was done


def test_env_transform_keys_are_read_so_an_env_without_them_is_refused():
    from torchrl.envs.transforms import Compose

    from torchrl_test.transforms import DatasetNorm, HoleFrame

    transform = Compose(HoleFrame("skill"), DatasetNorm({"proprio": {"loc": torch.zeros(16), "scale": torch.ones(16)}}))
    policy = HierarchicalPolicy(ScriptedActor(), context_length=3, target_return=1.0, observation_keys=OBS,
                                env_transform=transform)
    assert policy.env_transform is transform and policy.frame_keys == ["frame_rotation"]
    assert "frame_rotation" in policy.in_keys
    with pytest.raises(KeyError, match=r"no entry 'frame_rotation' \(act on TransformedEnv\(env, policy.env_transform"):
        policy(_step(0))
    td = _step(0)
    td.set("frame_rotation", torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64))
    assert int(policy(td)["skill"]) == int(Skill.PICK)
    plain = HierarchicalPolicy(ScriptedActor(), context_length=3, target_return=1.0, observation_keys=OBS)
    assert plain.env_transform is None and plain.frame_keys == [] and "frame_rotation" not in plain.in_keys


# -- issue 34: off the cell (optional skill_done, an action spec, the inference wrapper) --------

from torchrl.data import Bounded, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase, TransformedEnv  # noqa: E402
from torchrl.envs.transforms import Compose, RewardSum, StepCounter  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_test.modules import TESTInferenceWrapper, TESTModel  # noqa: E402


class PointMass(EnvBase):
    """A 2-D point pushed by its action towards the origin: ``("observation", "position")``, no
    ``skill_done``, no ``timestep``, a 2-dim action (nothing of the furniture cell)."""

    def __init__(self, max_steps=6):
        super().__init__(batch_size=[])
        self.max_steps = max_steps
        self.observation_spec = Composite(observation=Composite(position=Unbounded(shape=(2,))))
        self.action_spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, td):
        self._t = 0
        return TensorDict({("observation", "position"): torch.ones(2)}, batch_size=[])

    def _step(self, td):
        self._t += 1
        position = td["observation", "position"] + 0.1 * td["action"]
        return TensorDict({("observation", "position"): position, "reward": -position.norm().reshape(1),
                           "done": torch.tensor([self._t >= self.max_steps]),
                           "terminated": torch.tensor([self._t >= self.max_steps])}, batch_size=[])

    def _set_seed(self, seed):
        return seed


def _point_mass_example(h=4):
    return TensorDict({("observation", "position"): torch.randn(2, h, 2), "action": torch.zeros(2, h, 2),
                       "return_to_go": torch.zeros(2, h, 1), "skill": torch.zeros(2, h, dtype=torch.long),
                       "timestep": torch.arange(h).expand(2, h)}, batch_size=[2, h])


def _point_mass_env():
    return TransformedEnv(PointMass(), Compose(StepCounter(), RewardSum(in_keys=["reward"], out_keys=["episode_reward"])))


def test_inference_wrapper_drives_a_non_furniture_env():
    env = _point_mass_env()
    check_env_specs(env)
    model = TESTModel.from_example(_point_mass_example(), embed_dim=16, num_layers=1, num_heads=2,
                                   context_length=4, ensemble_size=2, seed=0)
    assert model.encoder.modalities == ("position",)
    actor = model.make_actor(spec=env.action_spec)
    assert actor.spec["action"] == env.action_spec
    policy = TESTInferenceWrapper(actor, target_return=0.0)
    assert policy.context_length == 4 and policy.action_dim == 2 and policy.skill_done_key is None
    td = env.rollout(9, policy, break_when_any_done=False)  # 6-step episodes: one reset inside
    assert td["action"].shape == (9, 2) and (td["skill"] == 0).all()
    windows = policy._window
    # the window holds the context of the episode's last steps (left-padded after the reset at
    # rollout step 6), like TorchRL's DecisionTransformerInferenceWrapper
    assert td["step_count"][-3:, 0].tolist() == [0, 1, 2]
    assert windows.batch_size == (1, 4) and windows["mask"][0].tolist() == [False, True, True, True]
    assert windows["timestep"][0, 1:].tolist() == [0, 1, 2]
    torch.testing.assert_close(windows["observation", "position"][0, -1], td["observation", "position"][-1])
    torch.testing.assert_close(windows["action"][0, 1:], td["action"][-3:])
    assert (windows["return_to_go"] >= 0).all()


def test_skill_done_is_optional_and_the_stm_can_switch_alone():
    actor = ScriptedActor(next_skill=3)
    policy = HierarchicalPolicy(actor, context_length=3, target_return=1.0, observation_keys=OBS)
    assert "skill_done" not in policy.in_keys
    for t in range(3):
        out = policy(_step(t).exclude("skill_done"))  # no entry: never switches
        assert int(out["skill"]) == int(Skill.PICK)
    stm = HierarchicalPolicy(ScriptedActor(next_skill=3), context_length=3, target_return=1.0,
                             observation_keys=OBS, skill_done_key=None, stm_switching=True)
    assert int(stm(_step(0))["skill"]) == int(Skill.PICK)  # never at a reset
    assert int(stm(_step(1))["skill"]) == 3  # the STM's most likely skill differs: switch
    with pytest.raises(ValueError, match="stm_switching"):
        HierarchicalPolicy(ScriptedActor(), context_length=3, target_return=1.0, observation_keys=OBS,
                           skill_source="chain", stm_switching=True)


def test_action_size_comes_from_the_spec_not_the_cell():
    model = TESTModel.from_example(_point_mass_example(), embed_dim=16, num_layers=1, num_heads=2,
                                   context_length=4, ensemble_size=2, seed=0)
    step = TensorDict({("observation", "position"): torch.zeros(2), "timestep": torch.zeros((), dtype=torch.long),
                       "episode_reward": torch.zeros(1)}, batch_size=[])
    for kwargs in ({"action_spec": Bounded(-1, 1, (2,))}, {"spec": Bounded(-1, 1, (2,))}, {"action_dim": 2}, {}):
        policy = HierarchicalPolicy(model.make_actor(), context_length=4, target_return=1.0, **kwargs)
        assert policy(step.clone())["action"].shape == (2,)  # {}: the model's own action_dim
        assert policy._window["action"].shape == (1, 4, 2)

    class Anonymous(TensorDictModuleBase):  # reads the action token, says nothing of its size
        in_keys, out_keys = [("observation", "position"), "action"], ["action"]

        def forward(self, td):
            td.set("action", td["action"] * 0)
            return td

    policy = HierarchicalPolicy(Anonymous(), context_length=4, target_return=1.0)
    with pytest.raises(ValueError, match="action size is unknown"):
        policy(step.clone())
    assert HierarchicalPolicy(Anonymous(), context_length=4, target_return=1.0,
                              action_spec=Bounded(-1, 1, (3,)))(step.clone())["action"].shape == (3,)
