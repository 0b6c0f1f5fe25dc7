"""Every learned method trains and acts on a tiny dataset; checkpoints; bad input."""

import math

import pytest
import torch

from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.evaluation import (
    LEARNED_METHODS,
    LayoutError,
    evaluate_policy,
    initial_state_list,
    load_policy,
    make_eval_env,
    read_checkpoint,
    train_method,
)
from torchrl_test.modules.baselines import GMM, GSAPolicyNet, LSTMGMMNet
from torchrl_test.objectives.behavior_cloning import BCLoss
from torchrl_test.trainers import ContextWindows

TINY = {
    "test": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2},
    "test_wo_tepo": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2},
    "test_wo_stm": {"embed_dim": 16, "num_layers": 1, "num_heads": 2, "ensemble_size": 2},
    "lstm_gmm": {"hidden_size": 16},
    "bc_gsa": {"hidden": 16},
}


@pytest.fixture(scope="module")
def steps():
    return synthetic_trajectories(6, seed=0)


@pytest.mark.parametrize("method", LEARNED_METHODS)
def test_method_trains_and_acts_in_the_cell(method, steps, tmp_path):
    path = train_method(method, steps, tmp_path / f"{method}.pt", num_batches=3, batch_size=4, context_length=5,
                        model=TINY[method], seed=0)
    ckpt = read_checkpoint(path)
    assert ckpt["method"] == method and ckpt["train"]["num_batches"] == 3
    assert ("tactile" in ckpt["layout"]) == (method != "test_wo_tepo")
    env = make_eval_env("square_table", seed=0)
    policy = load_policy(path, env=env)
    rollout = env.rollout(4, policy)
    assert rollout["action"].abs().max() <= 1.0 and rollout.shape[0] == 4
    states = initial_state_list("square_table", 1, seed=0)
    eps = evaluate_policy(policy, "square_table", states, max_steps=3, progress=False)
    assert eps[0]["episode_steps"] <= 3


def test_same_seed_same_checkpoint(steps, tmp_path):
    a = read_checkpoint(train_method("lstm_gmm", steps, tmp_path / "a.pt", num_batches=2, batch_size=4,
                                     model=TINY["lstm_gmm"], seed=1))
    b = read_checkpoint(train_method("lstm_gmm", steps, tmp_path / "b.pt", num_batches=2, batch_size=4,
                                     model=TINY["lstm_gmm"], seed=1))
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k


def test_ema_checkpoint_holds_the_average_of_the_weights_reproducibly(steps, tmp_path):
    def train(name, ema, batches=6, history_dropout=0.0):
        return read_checkpoint(train_method("lstm_gmm", steps, tmp_path / name, num_batches=batches, batch_size=4,
                                            model=TINY["lstm_gmm"], seed=1, ema_decay=ema,
                                            history_dropout=history_dropout))

    last, averaged, again = train("last.pt", None), train("ema.pt", 0.9), train("again.pt", 0.9)
    assert last["train"]["ema_decay"] is None and averaged["train"]["ema_decay"] == 0.9
    assert last["train"]["history_dropout"] == 0.0
    cut = train("cut.pt", None, history_dropout=0.5)  # other batches, so other weights; recorded
    assert cut["train"]["history_dropout"] == 0.5
    assert any(not torch.equal(v, cut["state_dict"][k]) for k, v in last["state_dict"].items())
    assert any(not torch.equal(v, averaged["state_dict"][k]) for k, v in last["state_dict"].items())
    for k, v in averaged["state_dict"].items():
        assert torch.equal(v, again["state_dict"][k]), k
    # after one optimizer step the average is the weights themselves
    one_last, one_ema = train("one.pt", None, batches=1), train("one_ema.pt", 0.9, batches=1)
    for k, v in one_last["state_dict"].items():
        assert torch.equal(v, one_ema["state_dict"][k]), k
    with pytest.raises(ValueError, match="decay"):
        train("bad.pt", 1.0)


@pytest.mark.parametrize("net_cls", [LSTMGMMNet, GSAPolicyNet])
def test_bc_loss_decreases(net_cls, steps):
    torch.manual_seed(0)
    kwargs = {"hidden_size": 32} if net_cls is LSTMGMMNet else {"hidden": 32}
    net = net_cls.from_example(steps, seed=0, **kwargs)
    if net_cls is GSAPolicyNet:
        net.fit_abstraction(steps, seed=0)
    loss = BCLoss(net.make_actor())
    windows = ContextWindows(steps, 5, 32, generator=torch.Generator().manual_seed(0))
    batch = windows.sample()
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    first = float(loss(batch)["loss_bc"].detach())
    for _ in range(60):
        opt.zero_grad()
        loss(batch)["loss_bc"].backward()
        opt.step()
    assert float(loss(batch)["loss_bc"].detach()) < first - 1.0


def test_gsa_abstract_state_is_the_nearest_centre(steps):
    net = GSAPolicyNet.from_example(steps, hidden=8, seed=0)
    with pytest.raises(RuntimeError, match="fit_abstraction"):
        net(steps[:2].copy())
    net.fit_abstraction(steps, seed=0)
    out = net(steps[:10].copy())
    c = (net._cluster_features(steps[:10]) - net.cluster_mean) / net.cluster_std
    nearest = torch.cdist(c, net.centers).argmin(-1)
    assert torch.equal(out["abstract_state"], nearest)
    assert len(out["abstract_state"].unique()) >= 1 and int(out["abstract_state"].max()) < net.num_clusters


def test_gmm_mode_and_log_prob():
    d = GMM(torch.tensor([[0.0, 3.0]]), torch.tensor([[[1.0, 1.0], [-2.0, 0.5]]]), torch.ones(1, 2, 2))
    assert d.deterministic_sample.tolist() == [[-2.0, 0.5]]
    lp = d.log_prob(torch.zeros(1, 2))
    w = torch.softmax(torch.tensor([0.0, 3.0]), 0)
    normal = torch.distributions.Normal(torch.tensor([[1.0, 1.0], [-2.0, 0.5]]), 1.0)
    expected = torch.logsumexp(w.log() + normal.log_prob(torch.zeros(2)).sum(-1), 0)
    assert float(lp) == pytest.approx(float(expected), abs=1e-5)


def test_mixture_scales_keep_a_floor_of_a_tenth_of_a_standardized_action(steps):
    # a collapsed mixture (scales near 0) acts with the wrong mode: the floor keeps them apart
    net = LSTMGMMNet.from_example(steps[:10].unsqueeze(0), hidden_size=8, seed=0)
    with torch.no_grad():
        net.head.bias.fill_(-30.0)
    scale = net(steps[:10].unsqueeze(0).copy())["gmm", "scale"]
    torch.testing.assert_close(scale, torch.full_like(scale, 0.1))


def test_checkpoint_of_another_observation_layout(steps, tmp_path):
    other = steps.clone()
    other.set(("observation", "proprio"), other["observation", "proprio"][:, :8].clone())
    with pytest.raises(ValueError, match="proprio.*17"):  # the hole frame needs the cell's layout
        train_method("lstm_gmm", other, tmp_path / "small.pt", num_batches=1, batch_size=4, model=TINY["lstm_gmm"])
    path = train_method("lstm_gmm", other, tmp_path / "small.pt", num_batches=1, batch_size=4, model=TINY["lstm_gmm"],
                        frame="world")
    env = make_eval_env("square_table", seed=0)
    with pytest.raises(LayoutError, match="proprio"):
        load_policy(path, env=env)


def test_bad_inputs(steps, tmp_path):
    with pytest.raises(ValueError, match="unknown method"):
        train_method("dreamer", steps, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not trained"):
        train_method("heuristic", steps, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="unknown furniture"):
        initial_state_list("bookshelf", 2)
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "missing.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a policy checkpoint"):
        load_policy(tmp_path / "other.pt")


def test_observations_are_standardized_with_the_dataset_statistics(steps, tmp_path):
    from torchrl_test.evaluation.normalization import ObservationNormalizer

    path = train_method("bc_gsa", steps, tmp_path / "gsa.pt", num_batches=1, batch_size=4, model=TINY["bc_gsa"],
                        frame="world")
    ckpt = read_checkpoint(path)
    stats = ckpt["observation_stats"]["proprio"]
    x = steps["observation", "proprio"]
    assert torch.allclose(stats["loc"], x.mean(0)) and torch.allclose(stats["scale"][3:], x.std(0)[3:])
    assert torch.isinf(stats["scale"][:3]).all()  # the tool's position in the cell: DEFAULT_IGNORE
    policy = load_policy(path)
    assert isinstance(policy.actor, ObservationNormalizer)
    # the wrapped network sees standardized inputs: its GSA normalization was fitted on them
    net = policy.actor.actor.module[0]
    assert net.input_mean[:17].abs().max() < 1e-4


def test_standardized_actions_are_trained_on_and_turned_back_into_the_cells_units(steps, tmp_path):
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    from torchrl_test.evaluation.normalization import ObservationNormalizer, action_stats
    from torchrl_test.transforms import to_hole_frame
    from torchrl_test.transforms.hole_frame import WORLD_FRAME_SKILLS

    constant = steps.clone()
    constant["action"][:, 6] = 0.3  # a dimension the data never varies keeps scale 1
    stats = action_stats(constant)
    assert torch.allclose(stats["loc"], constant["action"].mean(0))
    assert torch.allclose(stats["scale"][:6], constant["action"].std(0)[:6]) and stats["scale"][6] == 1.0
    # the wrapped actor sees standardized past actions and its action comes back in raw units
    echo = TensorDictModule(lambda a: a * 1, in_keys=["action"], out_keys=["action"])
    norm = ObservationNormalizer(echo, {}, action_stats=stats)
    seen = norm.normalize(TensorDict({"action": constant["action"]}, constant.shape))["action"]
    assert torch.allclose(seen[:, :6].mean(0), torch.zeros(6), atol=1e-5)
    assert torch.allclose(seen[:, :6].std(0), torch.ones(6), atol=1e-4)
    assert torch.allclose(norm(TensorDict({"action": constant["action"]}, constant.shape))["action"], constant["action"],
                          atol=1e-5)
    path = train_method("test", steps, tmp_path / "std.pt", num_batches=1, batch_size=4, context_length=5,
                        model=TINY["test"])  # the default
    ckpt = read_checkpoint(path)
    # the statistics of the actions it trained on: each skill's frame (the default)
    turned = to_hole_frame(steps, world_skills=WORLD_FRAME_SKILLS)
    assert torch.allclose(ckpt["action_stats"]["scale"], action_stats(turned)["scale"])
    assert load_policy(path).actor.actor.standardize_actions  # HoleFrameActor(ObservationNormalizer(...))
    plain = train_method("test", steps, tmp_path / "raw.pt", num_batches=1, batch_size=4, context_length=5,
                         model=TINY["test"], standardize_actions=False, frame="world")
    assert read_checkpoint(plain)["action_stats"] is None and not load_policy(plain).actor.standardize_actions


def test_taxel_grids_are_standardized_per_channel(steps):
    from torchrl_test.evaluation.normalization import observation_stats

    stats = observation_stats(steps, ["proprio", "tactile"])
    tactile = steps["observation", "tactile"]  # [N, pads, channels, rows, cols]
    assert stats["proprio"]["loc"].shape == (17,)
    assert stats["tactile"]["loc"].shape == (1, tactile.shape[2], 1, 1)
    depth = tactile[:, :, 0]
    torch.testing.assert_close(stats["tactile"]["loc"][0, 0, 0, 0], depth.mean())
    torch.testing.assert_close(stats["tactile"]["scale"][0, 0, 0, 0], depth.std())


def test_features_the_data_holds_constant_enter_the_network_as_zero(steps):
    # The square table's holes are all upright: the x and y parts of their quaternions never move
    # in its data. Divided by a floor they would turn the stool's 8-degree tilt into dozens of
    # standard deviations; with an infinite scale they are 0 everywhere.
    from torchrl_test.evaluation.normalization import observation_stats, standardize

    steps = steps.clone()
    vision = steps["observation", "vision"]
    vision[:, 11:13] = 0.0
    vision[:, 13] = 1.0 + 1e-5 * torch.randn(len(steps))  # a spread under min_std: constant too
    stats = observation_stats(steps, ["vision"], min_std=1e-3)["vision"]
    assert torch.isinf(stats["scale"][11:14]).all() and torch.isfinite(stats["scale"][:11]).all()
    deployed = steps[:3].clone()
    deployed["observation", "vision"][:, 11:14] = torch.tensor([0.07, -0.05, 0.9])
    z = standardize(deployed, {"vision": stats})["observation", "vision"]
    assert torch.equal(z[:, 11:14], torch.zeros(3, 3))
    torch.testing.assert_close(z[:, :11], (deployed["observation", "vision"][:, :11] - stats["loc"][:11]) / stats["scale"][:11])


def test_squashed_entries_are_resolved_near_zero_and_travel_in_the_checkpoint(steps, tmp_path):
    from torchrl_test.envs.task import VISION_TIP_OFFSET
    from torchrl_test.evaluation.normalization import DEFAULT_SQUASH, observation_stats

    stats = observation_stats(steps, ["vision"], squash=DEFAULT_SQUASH)["vision"]
    squash = stats["squash"]
    assert (squash[VISION_TIP_OFFSET] == 0.005).all() and squash.sum() == pytest.approx(0.015)
    x = steps["observation", "vision"]
    squashed = torch.tanh(x[:, VISION_TIP_OFFSET] / 0.005)
    torch.testing.assert_close(stats["loc"][VISION_TIP_OFFSET], squashed.mean(0))
    torch.testing.assert_close(stats["loc"][:3], x[:, :3].mean(0))  # the other entries: plain statistics
    # the default for every method; the policy applies the squash of its checkpoint
    path = train_method("bc_gsa", steps, tmp_path / "gsa.pt", num_batches=1, batch_size=4, model=TINY["bc_gsa"],
                        frame="world")  # the statistics above are the world frame's
    torch.testing.assert_close(read_checkpoint(path)["observation_stats"]["vision"]["squash"], squash)
    normalizer = load_policy(path).actor
    td = steps[:3].select(("observation", "vision")).clone()
    expected = (squashed[:3] - stats["loc"][VISION_TIP_OFFSET]) / stats["scale"][VISION_TIP_OFFSET]
    torch.testing.assert_close(normalizer.normalize(td)["observation", "vision"][:, VISION_TIP_OFFSET], expected)
    plain = train_method("bc_gsa", steps, tmp_path / "plain.pt", num_batches=1, batch_size=4, model=TINY["bc_gsa"],
                         squash=None)
    assert "squash" not in read_checkpoint(plain)["observation_stats"]["vision"]


def test_positions_in_the_cell_never_reach_the_network(steps, tmp_path):
    # Trained where the square table's holes stand, a policy that read the tool's or the hole's
    # position would head there on the stool; by default they enter as 0, the offsets between
    # the parts as they are (the hole's offset to the tool too: it depends on the furniture's grasp).
    from torchrl_test.envs.task import PROPRIO_TCP_POS, VISION_HOLE_FROM_TOOL, VISION_HOLE_POS
    from torchrl_test.evaluation.normalization import DEFAULT_IGNORE, observation_stats

    stats = observation_stats(steps, ["proprio", "vision"], ignore=DEFAULT_IGNORE)
    assert torch.isinf(stats["proprio"]["scale"][PROPRIO_TCP_POS]).all()
    kept = torch.ones(stats["vision"]["scale"].shape[0], dtype=torch.bool)
    for field in (VISION_HOLE_POS, VISION_HOLE_FROM_TOOL):
        assert torch.isinf(stats["vision"]["scale"][field]).all()
        kept[field] = False
    plain = observation_stats(steps, ["vision"])["vision"]["scale"]
    assert torch.equal(stats["vision"]["scale"][kept], plain[kept]) and torch.isfinite(plain[VISION_HOLE_POS]).all()
    from torchrl_test.evaluation.normalization import OBSERVATION_FIELDS, ignored_entries

    assert ignored_entries(["tcp_pos", "hole_pos", "hole_from_tool"]) == DEFAULT_IGNORE
    assert ignored_entries(["hole_pos", "hole_from_tool"]) == {"vision": [VISION_HOLE_POS, OBSERVATION_FIELDS["hole_from_tool"][1]]}
    with pytest.raises(ValueError, match="hole_xyz"):
        ignored_entries(["hole_xyz"])
    path = train_method("bc_gsa", steps, tmp_path / "gsa.pt", num_batches=1, batch_size=4, model=TINY["bc_gsa"],
                        frame="world")
    td = steps[:3].select(("observation", "vision"), ("observation", "proprio")).clone()
    moved = td.clone()
    moved["observation", "vision"][:, VISION_HOLE_POS] += 0.05
    moved["observation", "proprio"][:, PROPRIO_TCP_POS] += 0.05
    normalizer = load_policy(path).actor
    for m in ("vision", "proprio"):
        torch.testing.assert_close(normalizer.normalize(moved)["observation", m], normalizer.normalize(td)["observation", m])
    with pytest.raises(ValueError, match="ignore names modalities"):
        observation_stats(steps, ["proprio"], ignore={"vision": [VISION_HOLE_POS]})
    with pytest.raises(ValueError, match="vector observations"):
        observation_stats(steps, ["tactile"], ignore={"tactile": [slice(0, 1)]})


def test_a_radial_squash_keeps_the_direction_and_travels_in_the_checkpoint(steps, tmp_path):
    # Element by element, any far offset reads as a diagonal; squashed as one vector its length
    # saturates and its direction stays.
    from torchrl_test.envs.task import VISION_AXIS_TURN, VISION_TIP_OFFSET
    from torchrl_test.evaluation.normalization import observation_stats, squashed_entries

    radial = squashed_entries({"tip_offset": {"scale": 0.005, "mode": "radial"}, "axis_turn": 0.05})
    stats = observation_stats(steps, ["vision"], squash=radial)["vision"]
    path = train_method("bc_gsa", steps, tmp_path / "radial.pt", num_batches=1, batch_size=4, model=TINY["bc_gsa"],
                        squash=radial, frame="world")
    normalizer = load_policy(path).actor
    td = steps[:2].select(("observation", "vision")).clone()
    td["observation", "vision"][:, VISION_TIP_OFFSET] = torch.tensor([[0.046, -0.18, 0.004], [0.001, 0.0, 0.0]])
    z = normalizer.normalize(td)["observation", "vision"][:, VISION_TIP_OFFSET]
    squashed = z * stats["scale"][VISION_TIP_OFFSET] + stats["loc"][VISION_TIP_OFFSET]
    far, near = squashed
    assert far.norm() == pytest.approx(1.0, abs=1e-4)
    torch.testing.assert_close(far, torch.tensor([0.046, -0.18, 0.004]) / torch.tensor([0.046, -0.18, 0.004]).norm())
    torch.testing.assert_close(near, torch.tensor([math.tanh(0.2), 0.0, 0.0]))
    x = steps["observation", "vision"][:, VISION_TIP_OFFSET]
    n = x.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    torch.testing.assert_close(stats["loc"][VISION_TIP_OFFSET], (x * torch.tanh(n / 0.005) / n).mean(0))
    turn = steps["observation", "vision"][:, VISION_AXIS_TURN]
    torch.testing.assert_close(stats["loc"][VISION_AXIS_TURN], torch.tanh(turn / 0.05).mean(0))


def test_squash_refuses_bad_specifications(steps):
    from torchrl_test.evaluation.normalization import observation_stats

    with pytest.raises(ValueError, match="squash scale must be > 0"):
        observation_stats(steps, ["vision"], squash={"vision": [(slice(0, 3), 0.0)]})
    with pytest.raises(ValueError, match="not among"):
        observation_stats(steps, ["proprio"], squash={"pixels": [(slice(0, 3), 0.01)]})
    with pytest.raises(ValueError, match="vector observations"):
        observation_stats(steps, ["tactile"], squash={"tactile": [(slice(0, 3), 0.01)]})


def test_squashed_entries_name_their_fields():
    from torchrl_test.envs.task import VISION_TIP_OFFSET
    from torchrl_test.evaluation.normalization import DEFAULT_SQUASH, squashed_entries

    assert squashed_entries({"tip_offset": 0.005}) == DEFAULT_SQUASH == {"vision": [(VISION_TIP_OFFSET, 0.005)]}
    assert squashed_entries({"tip_offset": None}) == {}
    assert squashed_entries({"tip_offset": {"scale": 0.005}}) == DEFAULT_SQUASH
    assert squashed_entries({"tip_offset": {"scale": 0.005, "mode": "radial"}}) == {
        "vision": [(VISION_TIP_OFFSET, 0.005, "radial")]}
    for bad, match in (({"tip_offset": {"scale": 0.005, "mode": "polar"}}, "polar"),
                       ({"tip_offset": {"size": 0.005}}, "scale or")):
        with pytest.raises(ValueError, match=match):
            squashed_entries(bad)
    for bad, match in (({"tip_xyz": 0.01}, "tip_xyz"), ({"tip_offset": -0.01}, "> 0"), ({"tip_offset": "1cm"}, "> 0")):
        with pytest.raises(ValueError, match=match):
            squashed_entries(bad)


def test_observation_fields_are_disjoint_entries_of_the_layout():
    from torchrl_test.envs.task import PROPRIO_DIM, VISION_DIM
    from torchrl_test.evaluation.normalization import OBSERVATION_FIELDS

    dims = {"proprio": PROPRIO_DIM, "vision": VISION_DIM}
    taken = {m: torch.zeros(d, dtype=torch.long) for m, d in dims.items()}
    for name, (modality, index) in OBSERVATION_FIELDS.items():
        entries = range(dims[modality])[index]
        assert len(entries) > 0, name
        taken[modality][list(entries)] += 1
    assert all(int(t.max()) == 1 for t in taken.values()), "two fields share an entry"


def test_checkpoint_records_the_beta_of_its_loss(steps, tmp_path):
    path = train_method("test", steps, tmp_path / "t.pt", num_batches=1, batch_size=4, context_length=5,
                        model=TINY["test"], beta=0.25)
    assert read_checkpoint(path)["train"]["beta"] == 0.25


def test_rollout_evaluator_plugs_into_the_evaluation_hook(steps, tmp_path):
    from torchrl_test.evaluation import rollout_evaluator
    from torchrl_test.trainers import EvaluationHook

    policy = load_policy(train_method("lstm_gmm", steps, tmp_path / "l.pt", num_batches=1, batch_size=4,
                                      model=TINY["lstm_gmm"]))
    evaluate = rollout_evaluator(policy, num_episodes=1)
    first = evaluate()
    assert first["steps"] == 80.0 and first["success"] == 0.0
    logged = EvaluationHook(evaluate, interval=1)()
    assert logged["eval/return"] == pytest.approx(first["return"])  # same states, deterministic policy


def test_checkpoint_of_another_dataset_schema(steps, tmp_path):
    from torchrl_test.data.dataset import SCHEMA_VERSION

    old = train_method("lstm_gmm", steps, tmp_path / "old.pt", num_batches=1, batch_size=4, model=TINY["lstm_gmm"],
                       dataset_schema=SCHEMA_VERSION - 1)
    with pytest.raises(LayoutError, match="schema version"):
        load_policy(old)
    ok = train_method("lstm_gmm", steps, tmp_path / "ok.pt", num_batches=1, batch_size=4, model=TINY["lstm_gmm"],
                      dataset_schema=SCHEMA_VERSION)
    assert load_policy(ok).context_length == 10


def test_a_list_of_checkpoints_deploys_as_their_ensemble(steps, tmp_path):
    paths = [train_method("test", steps, tmp_path / f"t{s}.pt", num_batches=2, batch_size=4, context_length=5,
                          model=TINY["test"], seed=s) for s in (0, 1)]
    env = make_eval_env("square_table", seed=0)
    td = env.reset()
    singles = [load_policy(p, env=env) for p in paths]
    ensemble = load_policy(paths, env=env)
    assert ensemble.target_return == pytest.approx(sum(p.target_return for p in singles) / 2)
    # The first step's windows are the same for every policy: the ensemble acts with the mean action.
    actions = [p(td.clone())["action"] for p in singles]
    assert not torch.allclose(actions[0], actions[1])
    torch.testing.assert_close(ensemble(td.clone())["action"], (actions[0] + actions[1]) / 2)
    window = ContextWindows(steps, 5, 2)[torch.tensor([3, 10])]  # any two windows of the dataset's schema
    logits = [m(window.copy())["skill_logits"] for m in ensemble.actor.actors]
    mixed = torch.stack([x.softmax(-1) for x in logits]).mean(0)
    torch.testing.assert_close(ensemble.actor(window.copy())["skill_logits"].softmax(-1), mixed)
    short = train_method("test", steps, tmp_path / "short.pt", num_batches=1, batch_size=4, context_length=3,
                         model=TINY["test"])
    with pytest.raises(ValueError, match="context_length"):
        load_policy([paths[0], short])
    with pytest.raises(ValueError, match="non-empty"):
        load_policy([])
    env.close()


def test_skill_embeddings_are_the_deployed_encoders_of_the_first_member(steps, tmp_path):
    from torchrl_test.evaluation.pipeline import skill_embeddings

    paths = [train_method("test", steps, tmp_path / f"t{s}.pt", num_batches=2, batch_size=4, context_length=5,
                          model=TINY["test"], seed=s) for s in (0, 1)]
    env = make_eval_env("square_table", seed=0)
    rollout = env.rollout(6, load_policy(paths[1], env=env))
    first, second = (skill_embeddings(load_policy(p), rollout) for p in paths)
    assert first.shape == (6, TINY["test"]["embed_dim"]) and not (first == second).all()
    assert (skill_embeddings(load_policy(paths), rollout) == first).all()
    lstm = train_method("lstm_gmm", steps, tmp_path / "l.pt", num_batches=1, batch_size=4, model=TINY["lstm_gmm"])
    with pytest.raises(ValueError, match="no 'hidden'"):
        skill_embeddings(load_policy(lstm), rollout)
    env.close()
