"""ActorEnsemble: the batched pass over stacked members equals the members called one by one."""

import pytest
import torch
from tensordict.nn import InteractionType, set_interaction_type

from torchrl_test.data import every_window
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.modules import ActorEnsemble, HierarchicalPolicy, StackedTEST, TESTModel

H = 6
SIZES = dict(embed_dim=16, num_layers=2, num_heads=2, dropout=0.1, context_length=H, ensemble_size=3)
KEYS = ["hidden", "skill_logits", "loc", "scale", ("ensemble", "loc"), ("ensemble", "scale"),
        "action_uncertainty", "action"]


@pytest.fixture(scope="module")
def steps():
    return synthetic_trajectories(3, seed=0)


@pytest.fixture(scope="module")
def batch(steps):
    return every_window(steps, H)[torch.tensor([0, 3, 10, 20])]  # the first one padded


def _members(batch, seeds=(0, 1, 2), **kwargs):
    nets = [TESTModel.from_example(batch, **{**SIZES, **kwargs}, seed=s).eval() for s in seeds]
    return nets, [net.make_actor() for net in nets]


def _assert_close(out, ref, keys=KEYS):
    for key in keys:
        torch.testing.assert_close(out[key], ref[key], atol=1e-5, rtol=1e-4, msg=str(key))


@pytest.mark.parametrize("kwargs", [{}, {"skill_heads": True}, {"drop_modalities": ["tactile"]}])
def test_the_batched_pass_equals_the_members_called_one_by_one(batch, kwargs):
    _, actors = _members(batch, **kwargs)
    ensemble = ActorEnsemble(actors)
    assert ensemble.batched and isinstance(ensemble.stacked, StackedTEST)
    with torch.no_grad():
        looped = ensemble.forward_looped(batch.copy())
        out = ensemble(batch.copy())
        _assert_close(out, looped)
        last = ensemble(batch.copy(), last_step=True)  # the window's last step alone
        assert last.batch_size == (4, 1)
        _assert_close(last, looped[:, -1:])
        _assert_close(ensemble(batch[1].copy()), looped[1])  # an unbatched window
        padded = batch[:1].copy()
        assert not padded["mask"].all()
        _assert_close(ensemble(padded), looped[:1])


def test_the_members_are_called_one_by_one_where_the_batched_pass_would_differ(batch):
    nets, actors = _members(batch, seeds=(0, 1))
    ensemble = ActorEnsemble(actors)
    assert ensemble.stacked.applies() is False  # gradients on
    with torch.no_grad():
        assert ensemble.stacked.applies()
        with set_interaction_type(InteractionType.RANDOM):  # a sample, not the loc
            assert not ensemble.stacked.applies()
        nets[1].encoder.dropped_modalities = ["tactile"]  # the members drop different modalities
        assert not ensemble.stacked.applies()
        _assert_close(ensemble(batch.copy()), ensemble.forward_looped(batch.copy()))
        nets[1].encoder.dropped_modalities = []
        nets[0].train()
        assert not ensemble.stacked.applies()
        nets[0].eval()
        for p in nets[1].parameters():  # weights changed after building: refresh() restacks them
            p.mul_(0.5)
        ensemble.stacked.refresh()
        _assert_close(ensemble(batch.copy()), ensemble.forward_looped(batch.copy()))


def test_members_of_other_builds_are_called_one_by_one(batch):
    _, actors = _members(batch, seeds=(0,))
    _, wider = _members(batch, seeds=(1,), embed_dim=32)
    _, full = _members(batch, seeds=(0, 1), covariance="full")
    assert not ActorEnsemble([*actors, *wider]).batched
    assert not ActorEnsemble(full).batched
    assert not ActorEnsemble(actors).batched  # one member: nothing to stack
    assert not ActorEnsemble(_members(batch, seeds=(0, 1))[1], batched=False).batched
    with pytest.raises(ValueError, match="cannot act batched"):
        ActorEnsemble(full, batched=True)


def test_a_hierarchical_policy_over_the_batched_ensemble_acts_as_over_the_looped_one(steps, batch):
    _, actors = _members(batch, skill_heads=True)
    policies = [HierarchicalPolicy(ActorEnsemble(actors, batched=b), context_length=H, target_return=1.0,
                                   record_keys=["hidden"]) for b in (True, False)]
    assert policies[0].actor.batched and not policies[1].actor.batched
    for t in range(2 * H):
        step = steps[t].select(*policies[0].observation_keys, "timestep").clone()
        step.set("skill_done", torch.tensor([t == 4]))
        step.set("episode_reward", torch.tensor([0.1 * t]))
        outs = [policy(step.clone()) for policy in policies]
        _assert_close(outs[0], outs[1], keys=["action", "skill", "return_to_go", "hidden"])
