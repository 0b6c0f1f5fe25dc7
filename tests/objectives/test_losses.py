"""STMLoss, TEPOLoss and TESTLoss against TorchRL's loss-test contract, plus overfitting."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torchrl.modules import IndependentNormal, ProbabilisticActor

from torchrl_test.data import every_window
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.modules import TESTModel
from torchrl_test.objectives import STMLoss, TEPOLoss, TESTLoss

H, B = 5, 6
SMALL = dict(embed_dim=16, num_layers=1, num_heads=2, dropout=0.0, context_length=H, ensemble_size=2)


def windows_ending_at(steps, ends, context_length):
    """The ``[len(ends), H]`` windows the dataset's sampler draws that end at steps ``ends``."""
    return every_window(steps, context_length)[torch.as_tensor(ends)]


@pytest.fixture(scope="module")
def batch():
    return windows_ending_at(synthetic_trajectories(3, seed=0), [0, 2, 7, 15, 30, 40], H)  # the first two are left-padded


def test_model(batch, seed=0):
    return TESTModel.from_example(batch, seed=seed, **SMALL)


test_model.__test__ = False  # a factory, not a test


def make(kind, batch, seed=0, **kwargs):
    model = test_model(batch, seed)
    if kind == "stm":
        return STMLoss(model.skill_network(), **kwargs)
    if kind == "tepo":
        return TEPOLoss(model.make_actor(ensemble=True), **kwargs)
    return TESTLoss(model.make_actor(ensemble=True), **kwargs)


KINDS = ["stm", "tepo", "test"]


def losses(out):
    return {k: v for k, v in out.items() if k.startswith("loss_")}


@pytest.mark.parametrize("kind", KINDS)
def test_unknown_key_raises(kind, batch):
    loss = make(kind, batch)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(not_a_key="x")


@pytest.mark.parametrize("kind", KINDS)
def test_every_key_is_remappable(kind, batch):
    loss = make(kind, batch)
    reference = loss(batch)
    renamed = batch.clone()
    remap = {}
    for field in loss.tensor_keys.__dataclass_fields__:
        key = getattr(loss.tensor_keys, field)
        if field == "skill_logits":
            continue  # an output of the network, remapped on the network side
        new = f"renamed_{field}"
        if field == "mask":
            assert key == "auto"  # TorchRL's default: "mask", else ("collector", "mask"), else none
            key = "mask"
        renamed.set(new, renamed.get(key))
        if field not in ("action", "mask"):  # the model itself also reads these: keep both copies
            del renamed[key]
        remap[field] = new
    loss.set_keys(**remap)
    assert loss.loss_mask_key == "renamed_mask" == loss.tensor_keys.mask
    out = loss(renamed)
    for key, value in losses(reference).items():
        torch.testing.assert_close(out[key], value)
    renamed["renamed_mask"] = torch.ones_like(renamed["renamed_mask"])  # the renamed mask is the one read
    assert not torch.allclose(loss(renamed)["loss_nll" if kind != "stm" else "loss_stm"], out["loss_nll" if kind != "stm" else "loss_stm"])
    loss.set_keys(mask=None)
    assert loss.tensor_keys.mask == "auto"


def test_remapped_network_output_key(batch):
    model = test_model(batch)
    net = TensorDictSequential(model.encoder, TensorDictModule(model.stm.module, ["hidden"], ["my_logits"]))
    loss = STMLoss(net)
    loss.set_keys(skill_logits="my_logits")
    torch.testing.assert_close(loss(batch)["loss_stm"], STMLoss(model.skill_network())(batch)["loss_stm"])


@pytest.mark.parametrize("kind", KINDS)
def test_input_is_untouched(kind, batch):
    loss = make(kind, batch)
    before = batch.clone()
    keys = set(batch.keys(True, True))
    loss(batch)
    assert set(batch.keys(True, True)) == keys
    assert (batch == before).all()


@pytest.mark.parametrize("kind", KINDS)
def test_reductions_and_padding(kind, batch):
    mean = make(kind, batch)(batch)
    total = make(kind, batch, reduction="sum")(batch)
    per_step = make(kind, batch, reduction="none")(batch)
    mask = batch["mask"]
    assert not mask.all()
    for key, value in losses(per_step).items():
        if key == "loss_lambda":
            continue
        assert value.shape == (B, H), key
        assert (value[~mask] == 0).all()
        torch.testing.assert_close(total[key], value.sum())
        torch.testing.assert_close(mean[key], value.sum() / mask.sum())
    # targets at padded positions do not matter
    changed = batch.clone()
    changed["next_skill"][~mask] = 4
    changed["action"][~mask] = 0.9
    for key, value in losses(make(kind, batch)(changed)).items():
        torch.testing.assert_close(value, mean[key])


@pytest.mark.parametrize("kind", KINDS)
def test_no_mask_means_every_step_counts(kind, batch):
    unmasked = batch.exclude("mask")
    out = make(kind, batch, reduction="none")(unmasked)
    assert all(v.shape == (B, H) and (v != 0).all() for k, v in losses(out).items() if k != "loss_lambda")


@pytest.mark.parametrize("kind", KINDS)
def test_state_dict_round_trip(kind, batch):
    a, b = make(kind, batch, seed=0), make(kind, batch, seed=1)
    assert not torch.allclose(sum(losses(a(batch)).values()), sum(losses(b(batch)).values()))
    b.load_state_dict(a.state_dict())
    for key, value in losses(a(batch)).items():
        torch.testing.assert_close(b(batch)[key], value)


def _grad_owners(loss, out, groups):
    """For each loss_* entry, the names of the parameter groups it sends a gradient to."""
    reached = {}
    for key, value in losses(out).items():
        named = [(g, p) for g, params in groups.items() for p in params]
        grads = torch.autograd.grad(value, [p for _, p in named], retain_graph=True, allow_unused=True)
        reached[key] = {g for (g, _), grad in zip(named, grads, strict=True) if grad is not None and grad.abs().sum() > 0}
    return reached


def test_each_loss_reaches_exactly_its_parameters(batch):
    model = test_model(batch)
    loss = TESTLoss(model.make_actor(ensemble=True), learn_lambda=True, lambda_init=0.1, functional=False)
    groups = {
        "encoder": list(model.encoder.parameters()),
        "stm": list(model.stm.parameters()),
        "tepo": list(model.tepo.parameters()),
        "lambda": [loss.lambda_weight.log_lambda],
    }
    reached = _grad_owners(loss, loss(batch), groups)
    assert reached == {
        "loss_nll": {"encoder", "tepo"},
        "loss_entropy": {"encoder", "tepo"},
        "loss_lambda": {"lambda"},
        "loss_stm": {"encoder", "stm"},
    }
    # functional losses hold the parameters themselves
    functional = TESTLoss(model.make_actor(ensemble=True), learn_lambda=True, lambda_init=0.1)
    assert {id(p) for p in functional.parameters()} == {id(p) for p in model.parameters()} | {
        id(functional.lambda_weight.log_lambda)
    }


def test_alternating_mode_updates_one_objective_per_call(batch):
    loss = make("test", batch, mode="alternating")
    first, second, third = loss(batch), loss(batch), loss(batch)
    assert [int(o["phase"]) for o in (first, second, third)] == [0, 1, 0]
    assert first["loss_stm"].requires_grad and not first["loss_nll"].requires_grad
    assert second["loss_nll"].requires_grad and not second["loss_stm"].requires_grad
    with torch.no_grad():
        loss(batch)
    assert int(loss.phase) == 1  # evaluation does not advance the phase
    state = loss.state_dict()
    assert int(state["phase"]) == 1


def test_joint_equals_the_sum_of_the_separate_losses(batch):
    model = test_model(batch)
    joint = TESTLoss(model.make_actor(ensemble=True))(batch)
    stm = STMLoss(model.skill_network())(batch)
    tepo = TEPOLoss(model.make_actor(ensemble=True))(batch)
    torch.testing.assert_close(joint["loss_stm"], stm["loss_stm"])
    torch.testing.assert_close(joint["loss_nll"], tepo["loss_nll"])
    torch.testing.assert_close(joint["skill_accuracy"], stm["skill_accuracy"])


def test_functional_and_plain_networks_agree(batch):
    for kind in KINDS:
        a = make(kind, batch)(batch)
        b = make(kind, batch, functional=False)(batch)
        for key, value in losses(a).items():
            torch.testing.assert_close(b[key], value)


def test_ensemble_members_are_trained_by_their_own_likelihood(batch):
    model = test_model(batch)
    out = TEPOLoss(model.make_actor(ensemble=True), reduction="none", lambda_init=0.0)(batch)
    td = model(batch.copy())
    members = IndependentNormal(td["ensemble", "loc"], td["ensemble", "scale"])
    expected = -members.log_prob(batch["action"].unsqueeze(-2)).mean(-1)
    torch.testing.assert_close(out["loss_nll"], torch.where(batch["mask"], expected, 0.0))


def test_lambda_fixed_or_learned(batch):
    fixed = make("tepo", batch, lambda_init=0.2)
    out = fixed(batch)
    assert "loss_lambda" not in out.keys() and float(out["lambda"]) == pytest.approx(0.2)
    assert not any(p is fixed.lambda_weight.log_lambda for p in fixed.parameters())
    learned = make("tepo", batch, lambda_init=0.2, learn_lambda=True, target_entropy=1e3)
    opt = torch.optim.SGD([learned.lambda_weight.log_lambda], lr=0.1)
    out = learned(batch)
    out["loss_lambda"].backward()
    opt.step()
    # entropy far below the target: lambda grows
    assert float(learned(batch)["lambda"]) > 0.2
    assert make("tepo", batch, learn_lambda=True, lambda_init=0.1).lambda_weight.target_entropy == 0.0
    auto = make("tepo", batch, learn_lambda=True, lambda_init=0.1)
    auto(batch)
    assert float(auto.lambda_weight.target_entropy) == -7.0


def test_plain_mlp_actor_on_another_dataset():
    """The losses only need the keys: an MLP actor and a skill classifier on made-up data."""
    torch.manual_seed(0)
    td = TensorDict(
        {
            "obs": torch.randn(8, 3, 4),
            "act": torch.rand(8, 3, 2) * 2 - 1,
            "label": torch.randint(0, 3, (8, 3)),
            "valid": torch.ones(8, 3, dtype=torch.bool),
        },
        batch_size=[8, 3],
    )
    trunk = TensorDictModule(torch.nn.Linear(4, 16), ["obs"], ["h"])
    skill = TensorDictModule(torch.nn.Linear(16, 3), ["h"], ["skill_logits"])
    gauss = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(16, 4), NormalParamExtractor()), ["h"], ["loc", "scale"])
    actor = ProbabilisticActor(
        TensorDictSequential(trunk, skill, gauss), in_keys=["loc", "scale"], distribution_class=IndependentNormal
    )
    for loss in (STMLoss(TensorDictSequential(trunk, skill)), TEPOLoss(actor), TESTLoss(actor)):
        loss.set_keys(mask="valid")
        if "skill_target" in loss.tensor_keys.__dataclass_fields__:
            loss.set_keys(skill_target="label")
        if "action" in loss.tensor_keys.__dataclass_fields__:
            loss.set_keys(action="act")
        out = loss(td)
        assert all(torch.isfinite(v).all() for v in out.values())


def test_bad_inputs_name_the_key(batch):
    loss = make("test", batch)
    with pytest.raises(KeyError, match="next_skill"):
        loss(batch.exclude("next_skill"))
    bad = batch.clone()
    bad["next_skill"][0, 0] = 7  # at a padded step: junk there is ignored
    assert batch["mask"][-1, -1] and not batch["mask"][0, 0]
    assert torch.isfinite(loss(bad)["loss_stm"])
    bad["next_skill"][-1, -1] = 7  # at a real step: refused
    with pytest.raises(ValueError, match="skill targets"):
        loss(bad)
    loss.check_inputs = False  # the eager-mode check can be switched off (it is under torch.compile)
    with pytest.raises(IndexError):
        loss(bad)
    with pytest.raises(ValueError, match="reduction"):
        make("stm", batch, reduction="max")
    with pytest.raises(ValueError, match="mode"):
        make("test", batch, mode="interleaved")
    with pytest.raises(TypeError, match="get_dist"):
        TEPOLoss(test_model(batch))


def test_overfits_a_tiny_batch(batch):
    torch.manual_seed(0)
    loss = make("test", batch)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    history = []
    for _ in range(120):
        out = loss(batch)
        total = sum(losses(out).values())
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(out.detach())
    first, last = history[0], history[-1]
    for key in ("loss_stm", "loss_nll"):
        assert float(first[key] - last[key]) >= 0.9 * abs(float(first[key])), key
    assert float(last["skill_accuracy"]) == 1.0
    assert float(last["action_error"]) < 0.5 * float(first["action_error"])


@pytest.mark.parametrize("distribution,covariance", [("tanh_normal", "diag"), ("normal", "full")])
def test_other_distributions(batch, distribution, covariance):
    model = TESTModel.from_example(batch, seed=0, covariance=covariance, **SMALL)
    loss = TESTLoss(model.make_actor(distribution, ensemble=True), lambda_init=0.1)
    out = loss(batch)
    assert all(torch.isfinite(v).all() for v in out.values())
    sum(losses(out).values()).backward()
    assert all(p.grad is not None for p in model.tepo.parameters())


LEARNED = {"learn_lambda": True, "lambda_init": 0.1}


@pytest.mark.parametrize(
    "kind,extra",
    [("stm", {}), ("tepo", {}), ("tepo", LEARNED), ("test", {}), ("test", LEARNED), ("test", {"mode": "alternating"})],
)
def test_out_keys_describe_the_output(kind, batch, extra):
    loss = make(kind, batch, **extra)
    assert set(loss(batch).keys()) == set(loss.out_keys)
    assert "mask" not in loss.in_keys and "auto" not in loss.in_keys  # optional: not a required entry
    assert set(loss(batch.select(*loss.in_keys)).keys()) == set(loss.out_keys)


def _diag_actor(linear, scale):
    net = TensorDictModule(linear, in_keys=["obs"], out_keys=["loc"])
    fixed = TensorDictModule(lambda loc: torch.full_like(loc, scale), in_keys=["loc"], out_keys=["scale"])
    return ProbabilisticActor(TensorDictSequential(net, fixed), in_keys=["loc", "scale"],
                              distribution_class=IndependentNormal)


def test_beta_nll_gives_every_mean_a_squared_error_gradient():
    td = TensorDict(obs=torch.randn(8, 4, 3), action=torch.randn(8, 4, 2), batch_size=[8, 4])
    grads = {}
    for beta in (0.0, 1.0):
        for scale in (0.1, 1.0):
            torch.manual_seed(0)
            linear = torch.nn.Linear(3, 2)
            loss = TEPOLoss(_diag_actor(linear, scale), beta=beta, lambda_init=0.0, functional=False)
            loss(td)["loss_nll"].backward()
            grads[beta, scale] = linear.weight.grad.clone()
    # plain likelihood: the mean's gradient scales with 1 / sigma^2; beta = 1: it does not depend on sigma
    torch.testing.assert_close(grads[0.0, 0.1], 100 * grads[0.0, 1.0])
    torch.testing.assert_close(grads[1.0, 0.1], grads[1.0, 1.0])
    torch.testing.assert_close(grads[1.0, 1.0], grads[0.0, 1.0])  # sigma = 1: the same loss


def test_beta_nll_needs_a_diagonal_gaussian(batch):
    model = test_model(batch)
    with pytest.raises(ValueError, match="beta must lie in"):
        TEPOLoss(model.make_actor(ensemble=True), beta=2.0)
    full = TESTModel.from_example(batch, seed=0, covariance="full", **SMALL)
    loss = TEPOLoss(full.make_actor(ensemble=True), beta=0.5)
    with pytest.raises(ValueError, match="diagonal Gaussian"):
        loss(batch)
    out = make("test", batch, beta=0.5)(batch)  # the TEST ensemble is diagonal by default
    assert torch.isfinite(out["loss_nll"]) and out["loss_nll"].requires_grad


# -- issue 34: TanhNormal beta-NLL, "auto" target entropy from the actor's spec ----------------

from torchrl.data import Bounded  # noqa: E402
from torchrl.modules import TanhNormal  # noqa: E402

from torchrl_test.objectives.tepo import action_terms  # noqa: E402


def _mlp_actor(distribution_class=IndependentNormal, spec=None, action_dim=2, **distribution_kwargs):
    net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 2 * action_dim), NormalParamExtractor()),
                           in_keys=["obs"], out_keys=["loc", "scale"])
    return ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=distribution_class, spec=spec,
                              distribution_kwargs=distribution_kwargs or None)


@pytest.mark.parametrize("low,high", [(-1.0, 1.0), (-2.0, 3.0)])
def test_beta_nll_supports_tanh_normal(low, high):
    torch.manual_seed(0)
    loc, scale = torch.randn(4, 5, 2), torch.rand(4, 5, 2) + 0.2
    dist = TanhNormal(loc, scale, low=low, high=high)
    action = dist.sample()
    # beta -> 0: the per-dimension terms sum to the distribution's own log-likelihood
    log_prob, _ = action_terms(dist, action, batch_dims=2, beta=1e-12)
    torch.testing.assert_close(log_prob, dist.log_prob(action), rtol=1e-4, atol=1e-4)
    # beta = 1: weighted by the detached pre-tanh variance
    weighted, _ = action_terms(dist, action, batch_dims=2, beta=1.0)
    pre_tanh = torch.atanh(((action - (high + low) / 2) / ((high - low) / 2)).clamp(-1 + 1e-6, 1 - 1e-6))
    expected = (scale.pow(2) * (torch.distributions.Normal(loc, scale).log_prob(pre_tanh)
                                - torch.log((high - low) / 2 * (1 - torch.tanh(pre_tanh) ** 2)))).sum(-1)
    torch.testing.assert_close(weighted, expected, rtol=1e-3, atol=1e-3)
    # inside the loss, on an MLP actor with a bounded spec
    td = TensorDict(obs=torch.randn(4, 5, 3), action=action.clamp(low + 1e-3, high - 1e-3), batch_size=[4, 5])
    spec = Bounded(low * torch.ones(2), high * torch.ones(2), (2,))
    actor = _mlp_actor(TanhNormal, spec, low=low, high=high)
    out = TEPOLoss(actor, beta=0.5)(td)
    assert torch.isfinite(out["loss_nll"]) and out["loss_nll"].requires_grad


@pytest.mark.parametrize("action_dim", [1, 2, 4])
def test_target_entropy_auto_from_the_actor_spec(action_dim):
    """TorchRL's losses: target_entropy='auto' is -prod(action shape), from the actor's spec at construction."""
    spec = Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,))
    loss_fn = TEPOLoss(_mlp_actor(spec=spec, action_dim=action_dim), learn_lambda=True, lambda_init=0.1)
    assert loss_fn.target_entropy.item() == -action_dim  # before any batch
    td = TensorDict(obs=torch.randn(2, 3, 3), action=torch.zeros(2, 3, action_dim), batch_size=[2, 3])
    loss_fn(td)
    assert loss_fn.target_entropy.item() == -action_dim
    assert TEPOLoss(_mlp_actor(spec=spec, action_dim=action_dim), learn_lambda=True, lambda_init=0.1,
                    target_entropy=-0.5).target_entropy.item() == -0.5
    no_spec = TEPOLoss(_mlp_actor(action_dim=action_dim), learn_lambda=True, lambda_init=0.1)
    assert no_spec.target_entropy.item() == 0.0  # no spec: resolved from the first batch
    no_spec(td)
    assert no_spec.target_entropy.item() == -action_dim


def test_target_entropy_auto_follows_the_actors_sampled_key():
    net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 6), NormalParamExtractor()),
                           in_keys=["obs"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(net, in_keys=["loc", "scale"], out_keys=["act"], distribution_class=TanhNormal,
                               spec=Bounded(-torch.ones(3), torch.ones(3), (3,)))
    loss_fn = TEPOLoss(actor, learn_lambda=True, lambda_init=0.1)
    assert loss_fn.target_entropy.item() == -3.0
    loss_fn.set_keys(action="act")
    assert loss_fn.target_entropy.item() == -3.0
