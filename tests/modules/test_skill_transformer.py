"""The TEST model: shapes, token layout, causality, padding, modality masking, actors, seeding."""

import pytest
import torch
from tensordict.nn import InteractionType, set_interaction_type

from torchrl_test.data import every_window
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.modules import CausalTransformer, SkillTransformer, TESTModel

H = 6
SMALL = dict(embed_dim=16, num_layers=2, num_heads=2, dropout=0.0, context_length=H, seed=0, ensemble_size=3)


def windows_ending_at(steps, ends, context_length):
    """The ``[len(ends), H]`` windows the dataset's sampler draws that end at steps ``ends``."""
    return every_window(steps, context_length)[torch.as_tensor(ends)]


@pytest.fixture(scope="module")
def steps():
    return synthetic_trajectories(3, seed=0)


@pytest.fixture
def batch(steps):
    # windows ending at the first step (5 padded steps), mid-episode and late: full windows
    return windows_ending_at(steps, [0, 3, 10, 20], H)


@pytest.fixture
def model(batch):
    return TESTModel.from_example(batch, **SMALL).eval()


def test_output_shapes(model, batch):
    out = model(batch.copy())
    assert out["hidden"].shape == (4, H, 16)
    assert out["skill_logits"].shape == (4, H, 5)
    assert out["loc"].shape == out["scale"].shape == (4, H, 7)
    assert out["ensemble", "loc"].shape == out["ensemble", "scale"].shape == (4, H, 3, 7)
    assert out["action_uncertainty"].shape == (4, H, 7)
    assert torch.isfinite(out["hidden"]).all() and (out["scale"] > 0).all()
    assert model.encoder.token_names == ("return_to_go", "proprio", "vision", "tactile", "skill", "action")


def test_sizes_are_inferred_from_the_data(batch):
    narrow = batch.clone()
    narrow["observation", "proprio"] = narrow["observation", "proprio"][..., :5]
    narrow["action"] = narrow["action"][..., :3]
    model = TESTModel.from_example(narrow, **SMALL)
    out = model(narrow.copy())
    assert out["loc"].shape[-1] == 3
    with pytest.raises(ValueError, match=r"\('observation', 'proprio'\)"):
        model(batch.copy())


def test_full_covariance_and_pixels(batch):
    batch = batch.clone()
    batch["observation", "pixels"] = torch.randint(0, 255, (4, H, 3, 16, 16), dtype=torch.uint8)
    model = TESTModel.from_example(batch, covariance="full", **SMALL)
    assert "pixels" in model.encoder.modalities
    out = model(batch.copy())
    assert out["scale_tril"].shape == (4, H, 7, 7)
    assert out["ensemble", "scale_tril"].shape == (4, H, 3, 7, 7)
    dist = model.make_actor().get_dist(batch.copy())
    assert dist.batch_shape == (4, H) and torch.isfinite(dist.log_prob(batch["action"])).all()


def _hidden(model, td):
    return model.encoder(td.copy())["hidden"]


@pytest.mark.parametrize(
    "key",
    [("observation", "proprio"), ("observation", "vision"), ("observation", "tactile"), "return_to_go", "skill", "timestep"],
)
def test_changing_a_future_step_never_changes_earlier_outputs(model, batch, key):
    t = 3
    base = _hidden(model, batch)
    changed = batch.clone()
    value = changed.get(key)
    if value.dtype == torch.long:
        value[:, t:] = (value[:, t:] + 1) % 5
    else:
        # A seeded change of the input's own scale (reward-to-go is scaled down before its tokenizer).
        scale = 1.0 / model.encoder.rtg_tokenizer.scale if key == "return_to_go" else 1.0
        noise = torch.randn(value[:, t:].shape, generator=torch.Generator().manual_seed(0))
        value[:, t:] = value[:, t:] + scale * noise
    out = _hidden(model, changed)
    torch.testing.assert_close(out[:, :t], base[:, :t], rtol=0, atol=1e-6)
    # step t's own observations and skill are visible at its skill token
    assert not torch.allclose(out[-1, t], base[-1, t])


def test_the_action_of_a_step_is_not_seen_by_its_own_prediction(model, batch):
    t = 2
    changed = batch.clone()
    changed["action"][:, t] += 1.0
    base, out = _hidden(model, batch), _hidden(model, changed)
    torch.testing.assert_close(out[:, : t + 1], base[:, : t + 1], rtol=0, atol=1e-6)
    assert not torch.allclose(out[-1, t + 1], base[-1, t + 1])


def test_tokens_are_interleaved_step_by_step(model, batch):
    enc = model.encoder
    captured = {}
    handle = enc.backbone.register_forward_pre_hook(lambda mod, args: captured.update(seq=args[0]))
    try:
        enc(batch.copy())
    finally:
        handle.remove()
    seq = captured["seq"]
    T = enc.tokens_per_step
    assert seq.shape == (4, H * T, 16)
    step_emb = enc.timestep_embedding(batch["timestep"].clamp(0, enc.max_timestep - 1))
    expected = {
        0: enc.rtg_tokenizer(batch["return_to_go"]),
        1: enc.tokenizers["proprio"](batch["observation", "proprio"]),
        3: enc.tokenizers["tactile"](batch["observation", "tactile"]),
        T - 2: enc.skill_tokenizer(batch["skill"]),
        T - 1: enc.action_tokenizer(batch["action"]),
    }
    for j, token in expected.items():
        for t in range(H):
            torch.testing.assert_close(seq[:, t * T + j], token[:, t] + step_emb[:, t] + enc.token_type[j])


def test_padding_is_masked(model, batch):
    mask = batch["mask"]
    assert not mask[0, :-1].any() and mask[0, -1]
    base = model(batch.copy())
    changed = batch.clone()
    for key in [("observation", "proprio"), ("observation", "tactile"), "action", "return_to_go"]:
        value = changed.get(key)
        value[~mask] = 100.0
    out = model(changed)
    torch.testing.assert_close(out["hidden"][mask], base["hidden"][mask], rtol=0, atol=1e-5)
    assert torch.isfinite(out["hidden"]).all()


def test_context_longer_than_configured_is_rejected(model, steps):
    windows = windows_ending_at(steps, [10, 12], H + 1)
    with pytest.raises(ValueError, match="context_length"):
        model(windows)


def test_modality_masking_at_test_time(model, batch):
    enc = model.encoder
    base = enc(batch.copy())["hidden"]
    without = batch.exclude(("observation", "tactile"))
    with pytest.raises(KeyError, match="tactile"):
        enc(without.copy())
    with enc.dropping("tactile"):
        dropped = enc(without.copy())["hidden"]
        # the tactile entry is ignored while dropped
        torch.testing.assert_close(enc(batch.copy())["hidden"], dropped)
    assert torch.isfinite(dropped).all() and not torch.allclose(dropped, base)
    assert enc.dropped_modalities == frozenset()
    with pytest.raises(ValueError, match="cannot drop"):
        enc.dropped_modalities = ["smell"]


def test_modality_masking_at_train_time_and_ablation(batch):
    model = TESTModel.from_example(batch, modality_dropout=0.5, **SMALL)
    torch.manual_seed(0)
    a, b = model(batch.copy())["hidden"], model(batch.copy())["hidden"]
    assert not torch.allclose(a, b)  # random windows lose a modality in training mode
    model.eval()
    torch.testing.assert_close(model(batch.copy())["hidden"], model(batch.copy())["hidden"])
    ablation = TESTModel.from_example(batch, modalities=["proprio", "vision"], **SMALL)
    assert "tactile" not in ablation.encoder.token_names
    ablation(batch.exclude(("observation", "tactile")))


def test_action_dropout_hides_past_actions_in_training_only(batch):
    # With every action token dropped, the hidden state no longer depends on the actions.
    model = TESTModel.from_example(batch, action_dropout=0.999999, **SMALL)
    other = batch.copy()
    other["action"] = torch.randn_like(batch["action"])
    torch.testing.assert_close(model(batch.copy())["hidden"], model(other.copy())["hidden"])
    model.eval()
    assert not torch.allclose(model(batch.copy())["hidden"], model(other.copy())["hidden"])
    assert not any("missing_action" in k for k in TESTModel.from_example(batch, **SMALL).state_dict())  # old checkpoints load
    with pytest.raises(ValueError, match="action_dropout"):
        TESTModel.from_example(batch, action_dropout=1.0, **SMALL)


def test_wrong_shapes_name_the_key(model, batch):
    bad = batch.clone()
    bad["observation", "tactile"] = torch.zeros(4, H, 2, 4, 8, 7)
    with pytest.raises(ValueError, match="tactile"):
        model(bad)
    bad = batch.clone()
    bad["action"] = torch.zeros(4, H, 6)
    with pytest.raises(ValueError, match="action"):
        model(bad)
    bad = batch.clone()
    bad["skill"][0, 0] = 5
    with pytest.raises(ValueError, match="'skill' holds skills outside"):
        model(bad)


def test_skill_and_timestep_tables_start_at_the_scale_of_the_observation_tokens(batch):
    # An N(0, 1) timestep table (PyTorch's default) swamps the observation tokens: the model then
    # fits each timestep's mean action and ignores what it sees.
    enc = TESTModel.from_example(batch, **SMALL).encoder
    proprio = enc.tokenizers["proprio"](batch["observation", "proprio"]).detach()
    for table in (enc.timestep_embedding, enc.skill_tokenizer):
        assert table.weight.std() < 0.05 < proprio.std()


def test_same_seed_same_weights(batch):
    a, b = TESTModel.from_example(batch, **SMALL), TESTModel.from_example(batch, **SMALL)
    c = TESTModel.from_example(batch, **{**SMALL, "seed": 1})
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(a.parameters(), c.parameters(), strict=True))


@pytest.mark.parametrize("distribution", ["normal", "tanh_normal"])
def test_actor_deterministic_and_random_modes(model, batch, distribution):
    actor = model.make_actor(distribution)
    out = actor(batch.copy())
    loc = out["loc"]
    expected = loc if distribution == "normal" else torch.tanh(loc)
    torch.testing.assert_close(out["action"], expected)
    with set_interaction_type(InteractionType.RANDOM):
        sampled = actor(batch.copy())["action"]
    assert not torch.allclose(sampled, expected)
    ensemble = model.make_actor(distribution, ensemble=True).get_dist(batch.copy())
    assert ensemble.batch_shape == (4, H, 3)
    with pytest.raises(ValueError, match="distribution"):
        model.make_actor("cauchy")


def test_ensemble_mean_and_spread(batch):
    model = TESTModel.from_example(batch, **SMALL).eval()
    out = model(batch.copy())
    torch.testing.assert_close(out["loc"], out["ensemble", "loc"].mean(-2))
    torch.testing.assert_close(out["action_uncertainty"], out["ensemble", "loc"].std(-2, correction=0))
    assert (out["scale"] >= out["ensemble", "scale"].min(-2).values).all()
    single = TESTModel.from_example(batch, **{**SMALL, "ensemble_size": 1})
    assert single(batch.copy())["action_uncertainty"].abs().max() == 0


def test_skill_heads_give_each_skill_its_own_output_layer(batch):
    model = TESTModel.from_example(batch, **SMALL, skill_heads=True).eval()
    skill = batch["skill"]
    before = model(batch.copy())["loc"]
    with torch.no_grad():  # move the output layer of the batch's first skill only
        z = int(skill[0, -1])
        model.tepo.module.layer2.weight.unflatten(0, (model.tepo.module.num_skills, 3))[z] += 1.0
    changed = (model(batch.copy())["loc"] - before).abs().sum(-1) > 0
    assert changed[skill == z].all() and not changed[skill != z].any()
    shared = TESTModel.from_example(batch, **SMALL)
    assert shared.tepo.module.layer2.weight.shape[0] == 3  # one output layer (per member) for all skills


def test_skill_heads_gradients_are_the_same_on_every_run_on_several_threads():
    # Indexing the output layers by skill scatters their gradient with atomic adds on several CPU
    # threads, in another order on each run: the same seed gave other weights.
    from torchrl_test.modules.heads import EnsembleGaussianHead

    threads = torch.get_num_threads()
    torch.set_num_threads(max(2, threads))
    try:
        head = EnsembleGaussianHead(16, 7, 5, ensemble_size=5, skill_heads=True)
        hidden = torch.randn(64, 10, 16, generator=torch.Generator().manual_seed(0))
        skill = torch.arange(640).reshape(64, 10) % 5

        def gradient():
            head.zero_grad()
            loc, scale = head(hidden, skill)[:2]
            (loc.square().sum() + scale.sum()).backward()
            return [p.grad.clone() for p in head.parameters()]

        first = gradient()
        assert all(all(map(torch.equal, first, gradient())) for _ in range(5))
    finally:
        torch.set_num_threads(threads)


def test_unbatched_window_and_plain_backbone(model, batch):
    out = model(batch[2].copy())  # a single [H] window
    torch.testing.assert_close(out["loc"], model(batch.copy())["loc"][2], atol=1e-5, rtol=1e-5)
    net = CausalTransformer(8, num_layers=1, num_heads=2, max_tokens=4)
    with pytest.raises(ValueError, match="max_tokens"):
        net(torch.zeros(1, 5, 8))


def test_encoder_rejects_unknown_modalities():
    with pytest.raises(ValueError, match="feature_shapes"):
        SkillTransformer({"proprio": (3,)}, 2, modalities=["proprio", "tactile"])
    with pytest.raises(ValueError, match="tokenizer"):
        SkillTransformer({"odd": (2, 3)}, 2)


def test_reading_out_some_rows_equals_the_full_output():
    torch.manual_seed(0)
    net = CausalTransformer(16, num_layers=2, num_heads=2, dropout=0.0, max_tokens=12).eval()
    x = torch.randn(3, 12, 16)
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[0, :5] = False
    rows = torch.tensor([0, 4, 7, 11])
    for mask in (None, valid):
        full = net(x, mask)
        torch.testing.assert_close(net(x, mask, rows), full[:, rows], rtol=1e-5, atol=1e-6)


# -- issue 34: foreign observation layouts, make_actor(spec=), no graph break under compile ------

from tensordict import TensorDict  # noqa: E402
from torchrl.data import Bounded  # noqa: E402


def _foreign(observations, h=4, action_dim=3):
    return TensorDict({**observations, "action": torch.zeros(2, h, action_dim), "return_to_go": torch.zeros(2, h, 1),
                       "skill": torch.zeros(2, h, dtype=torch.long), "timestep": torch.arange(h).expand(2, h)},
                      batch_size=[2, h])


FOREIGN = dict(embed_dim=16, num_layers=1, num_heads=2, dropout=0.0, context_length=4, ensemble_size=2, seed=0)


@pytest.mark.parametrize("layout,kwargs,modalities,keys", [
    ({("observation", "position"): (5,)}, {}, ("position",), [("observation", "position")]),
    ({("observation", "position"): (5,), ("observation", "velocity"): (2,)}, {}, ("position", "velocity"),
     [("observation", "position"), ("observation", "velocity")]),
    ({"observation": (5,)}, {}, ("observation",), ["observation"]),
    ({"obs": (5,)}, {"observation_key": "obs"}, ("obs",), ["obs"]),
    ({"obs": (5,), "goal_pos": (3,)}, {"modalities": ["o", "g"], "modality_keys": {"o": "obs", "g": "goal_pos"}},
     ("o", "g"), ["obs", "goal_pos"]),
])
def test_from_example_reads_foreign_observations(layout, kwargs, modalities, keys):
    td = _foreign({k: torch.randn(2, 4, *s) for k, s in layout.items()})
    model = TESTModel.from_example(td, **kwargs, **FOREIGN)
    assert model.encoder.modalities == modalities
    assert list(model.encoder.modality_keys.values()) == keys
    # the model reads the observation: changing it changes the action
    changed = td.clone()
    changed.set(keys[0], changed.get(keys[0]) + 1.0)
    assert not torch.allclose(model(td.copy())["loc"], model(changed)["loc"])


def test_from_example_refuses_what_it_cannot_read():
    td = _foreign({"obs": torch.randn(2, 4, 5)})
    with pytest.raises(ValueError, match=r"cannot infer the observation modalities.*'obs'.*modality_keys"):
        TESTModel.from_example(td, **FOREIGN)


def test_make_actor_takes_a_spec():
    td = _foreign({("observation", "position"): torch.randn(2, 4, 5)})
    model = TESTModel.from_example(td, **FOREIGN)
    spec = Bounded(-2 * torch.ones(3), 2 * torch.ones(3), (3,))
    actor = model.make_actor("tanh_normal", spec=spec)
    assert actor.spec["action"] == spec
    dist = actor.get_dist(td.copy())
    assert float(dist.low.min()) == -2.0 and float(dist.high.max()) == 2.0
    with pytest.raises(ValueError, match="action_dim"):
        model.make_actor(spec=Bounded(-1, 1, (4,)))


def test_input_checks_are_eager_only_and_compile_has_no_graph_break(batch):
    model = TESTModel.from_example(batch, **SMALL).eval()
    bad = batch.copy()
    bad["skill"] = bad["skill"].clone()
    bad["skill"][0, -1] = 99
    with pytest.raises(ValueError, match="outside"):
        model(bad.copy())
    model.encoder.check_inputs = False  # the eager check can be switched off
    with pytest.raises(IndexError):
        model(bad.copy())
    model.encoder.check_inputs = True
    torch._dynamo.reset()
    explanation = torch._dynamo.explain(model)(batch.copy())
    assert explanation.graph_break_count == 0, [str(b.reason) for b in explanation.break_reasons]
    assert explanation.graph_count == 1
