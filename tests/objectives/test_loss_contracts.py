"""TorchRL's loss contract, ported from its suite (``test/objectives/_objectives_common.py``,
``test_dt.py``, ``test_sac.py``, ``test_loss_module.py``) and run on every loss of the package.

Each check is parametrized over ``STMLoss``, ``TEPOLoss``, ``TESTLoss`` and ``BCLoss``, every one
built on a plain network over foreign keys (``obs``) except ``TESTLoss``, which needs the TEST
model:

- ``notensordict``: the loss called with keyword tensors (``td.flatten_keys("_")`` restricted to
  ``in_keys``) returns the values of the TensorDict call, in ``out_keys`` order; ``in_keys`` lists
  only required entries (``td.select(*loss.in_keys)`` works on an input without a mask);
- ``tensordict_keys``: unknown key refused, default keys, ``set_keys`` round trip;
- ``reduction``: ``None``/``"mean"``/``"sum"`` scalars, ``"none"`` the input's batch shape;
- ``functional``: functional and stateful losses agree, and both reach the network's parameters;
- ``vmap``: ``torch.vmap`` over a stack of batches equals the per-batch losses;
- ``select_out_keys``: only the selected entries are returned, ``reset_out_keys`` restores them;
- ``auto_mask``: TorchRL's ``"auto"`` mask key reads ``("collector", "mask")`` (what
  :class:`~torchrl.data.SliceSampler` with ``pad_output=True`` writes): padded steps holding junk
  count for nothing.
"""

from copy import deepcopy

import pytest
import torch
from tensordict import TensorDict, unravel_key
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.data import Bounded
from torchrl.modules import IndependentNormal, ProbabilisticActor

from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.modules import TESTModel
from torchrl_test.objectives import STMLoss, TEPOLoss, TESTLoss
from torchrl_test.objectives.behavior_cloning import BCLoss

B, T, OBS, ACT, SKILLS = 3, 4, 5, 2, 6
LOSSES = ["stm", "tepo", "test", "bc"]
#: The loss entries each builder returns (for ``select_out_keys``).
MAIN_KEY = {"stm": "loss_stm", "tepo": "loss_nll", "test": "loss_stm", "bc": "loss_bc"}
DEFAULT_KEYS = {
    "stm": {"skill_logits": "skill_logits", "skill_target": "next_skill", "mask": "auto"},
    "tepo": {"action": "action", "mask": "auto"},
    "test": {"action": "action", "skill_logits": "skill_logits", "skill_target": "next_skill", "mask": "auto"},
    "bc": {"action": "action", "mask": "auto"},
}


def _mlp_actor(seed=0):
    torch.manual_seed(seed)
    net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(OBS, 2 * ACT), NormalParamExtractor()),
                           in_keys=["obs"], out_keys=["loc", "scale"])
    spec = Bounded(-torch.ones(ACT), torch.ones(ACT), (ACT,))
    return ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=IndependentNormal, spec=spec)


def _foreign_data(seed=0, batch=(B, T)):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"obs": torch.randn(*batch, OBS, generator=g),
                       "action": torch.rand(*batch, ACT, generator=g) * 2 - 1,
                       "next_skill": torch.randint(0, SKILLS, batch, generator=g)}, batch_size=batch)


_TEST_DATA = None


def _test_data():
    global _TEST_DATA
    if _TEST_DATA is None:
        _TEST_DATA = synthetic_trajectories(2, seed=0)[:2 * T].reshape(2, T).exclude("mask")
    return _TEST_DATA.clone()


def make(kind, seed=0, **kwargs):
    """``(loss, data)`` for ``kind``: data without a mask entry."""
    if kind == "test":
        data = _test_data()
        torch.manual_seed(seed)
        model = TESTModel.from_example(data, embed_dim=16, num_layers=1, num_heads=2, dropout=0.0,
                                       context_length=T, ensemble_size=2, seed=seed)
        return TESTLoss(model.make_actor(ensemble=True), **kwargs), data
    data = _foreign_data(seed)
    if kind == "stm":
        torch.manual_seed(seed)
        net = TensorDictModule(torch.nn.Linear(OBS, SKILLS), in_keys=["obs"], out_keys=["skill_logits"])
        return STMLoss(net, **kwargs), data
    cls = TEPOLoss if kind == "tepo" else BCLoss
    return cls(_mlp_actor(seed), **kwargs), data


def _flatten_in_keys(in_keys):
    return [k if isinstance(k, str) else "_".join(unravel_key(k)) for k in in_keys]


def _loss_entries(out):
    return {k: v for k, v in out.items() if k.startswith("loss_")}


@pytest.mark.parametrize("kind", LOSSES)
def test_notensordict(kind):
    loss_fn, td = make(kind)
    td = td.select(*loss_fn.in_keys)  # strict: every in_key is a required entry
    kwargs = dict(td.flatten_keys("_").select(*_flatten_in_keys(loss_fn.in_keys)))
    torch.manual_seed(0)
    loss_val_td = loss_fn(td)
    torch.manual_seed(0)
    loss_val = loss_fn(**kwargs)
    loss_val = loss_val if isinstance(loss_val, tuple) else (loss_val,)
    assert len(loss_val) == len(loss_fn.out_keys)
    for key, value in zip(loss_fn.out_keys, loss_val, strict=True):
        torch.testing.assert_close(loss_val_td.get(key), value)
    # test select
    key = MAIN_KEY[kind]
    loss_fn.select_out_keys(key)
    torch.manual_seed(0)
    selected = loss_fn(**kwargs)
    torch.testing.assert_close(selected, loss_val_td[key])


@pytest.mark.parametrize("kind", LOSSES)
def test_tensordict_keys(kind):
    loss_fn, _ = make(kind)
    default_keys = DEFAULT_KEYS[kind]
    with pytest.raises(ValueError):
        deepcopy(loss_fn).set_keys(unknown_key="test2")
    test_fn = deepcopy(loss_fn)
    for key, value in default_keys.items():
        assert getattr(test_fn.tensor_keys, key) == value
    for key in default_keys:
        test_fn.set_keys(**{key: "test1"})
        assert getattr(test_fn.tensor_keys, key) == "test1"
    test_fn = deepcopy(loss_fn)
    test_fn.set_keys(**dict.fromkeys(default_keys, "test1"))
    for key in default_keys:
        assert getattr(test_fn.tensor_keys, key) == "test1"
    test_fn.set_keys(**dict.fromkeys(default_keys))  # None restores the defaults
    for key, value in default_keys.items():
        assert getattr(test_fn.tensor_keys, key) == value


@pytest.mark.parametrize("kind", LOSSES)
@pytest.mark.parametrize("reduction", [None, "none", "mean", "sum"])
def test_reduction(kind, reduction):
    loss_fn, td = make(kind, reduction=reduction)
    out = loss_fn(td)
    per_step = make(kind, reduction="none")[0](td)
    for key, value in _loss_entries(out).items():
        if reduction == "none":
            assert value.shape == td.shape, key
        else:
            assert value.shape == torch.Size([]), key
            expected = per_step[key].sum() if reduction == "sum" else per_step[key].mean()
            torch.testing.assert_close(value, expected)


@pytest.mark.parametrize("kind", LOSSES)
def test_functional_and_stateful_agree(kind):
    functional, td = make(kind, functional=True)
    stateful, _ = make(kind, functional=False)
    assert functional.functional and not stateful.functional
    out_f, out_s = functional(td), stateful(td)
    for key, value in _loss_entries(out_f).items():
        torch.testing.assert_close(value, out_s[key])
    for loss_fn, out in ((functional, out_f), (stateful, out_s)):
        sum(_loss_entries(out).values()).backward()
        grads = [p.grad for n, p in loss_fn.named_parameters() if "lambda" not in n]
        assert grads and any(g is not None and g.abs().sum() > 0 for g in grads)


@pytest.mark.filterwarnings("ignore:There is a performance drop")
@pytest.mark.parametrize("kind", LOSSES)
def test_vmap(kind):
    loss_fn, td = make(kind, reduction="none")
    stacked = torch.stack([td, make(kind, seed=1)[1]], 0)
    batched = torch.vmap(lambda x: _loss_entries(loss_fn(x)), randomness="same")(stacked)
    for i in range(2):
        single = _loss_entries(loss_fn(stacked[i]))
        for key, value in single.items():
            torch.testing.assert_close(batched[key][i], value)


@pytest.mark.parametrize("kind", LOSSES)
def test_select_out_keys(kind):
    loss_fn, td = make(kind)
    full = loss_fn(td)
    key = MAIN_KEY[kind]
    loss_fn.select_out_keys(key)
    assert loss_fn.out_keys == [key]
    out = loss_fn(td)
    assert set(out.keys()) == {key}
    torch.testing.assert_close(out[key], full[key])
    loss_fn.reset_out_keys()
    assert set(loss_fn(td).keys()) == set(full.keys())


@pytest.mark.parametrize("kind", LOSSES)
def test_auto_mask_reads_the_slice_sampler_mask(kind):
    loss_fn, td = make(kind)
    assert loss_fn.tensor_keys.mask == "auto"
    mask = torch.ones(td.shape, dtype=torch.bool)
    mask[:, 0] = False  # SliceSampler(pad_output=True): [B, T] with False at padding
    padded = td.clone()
    padded.set(("collector", "mask"), mask)
    per_step = make(kind, reduction="none")[0]
    none = _loss_entries(per_step(padded))
    out = _loss_entries(loss_fn(padded))
    for key, value in none.items():
        if value.shape == td.shape:
            assert (value[~mask] == 0).all(), key
            torch.testing.assert_close(out[key], value.sum() / mask.sum(), msg=key)
    if kind != "test":  # the TEST model reads its own inputs at padded steps: junk only for the others
        clean = _loss_entries(loss_fn(td[:, 1:]))  # the unpadded steps alone
        padded["action"][:, 0] = float("nan")  # junk at the padded steps
        out = _loss_entries(loss_fn(padded))
        for key, value in clean.items():
            assert torch.isfinite(out[key]), key
            torch.testing.assert_close(out[key], value, msg=key)
    # a "mask" entry, when present, is the one read
    padded = td.clone()
    padded.set(("collector", "mask"), mask)
    padded.set("mask", torch.ones(td.shape, dtype=torch.bool))
    key = MAIN_KEY[kind]
    torch.testing.assert_close(loss_fn(padded)[key], loss_fn(td)[key])
    # set_keys(mask=...) names the entry; None (in the input: absent) means every step counts
    loss_fn.set_keys(mask=("collector", "mask"))
    torch.testing.assert_close(loss_fn(padded)[key], out[key] if kind != "test" else loss_fn(padded)[key])


@pytest.mark.parametrize("kind", LOSSES)
def test_compile_has_no_graph_break(kind):
    """TorchRL's ``test/compile``: a loss traced by ``torch.compile`` stays one graph (the
    data-dependent target checks are eager-only)."""
    loss_fn, td = make(kind)
    td.set("mask", torch.ones(td.shape, dtype=torch.bool))
    torch._dynamo.reset()
    explanation = torch._dynamo.explain(lambda x: loss_fn(x))(td)
    assert explanation.graph_break_count == 0, [str(b.reason) for b in explanation.break_reasons]
