"""The compiled training step: one graph, the eager losses to tolerance, checks outside the graph."""

import pytest
import torch

from torchrl_test.data import window_replay_buffer
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.methods import check_config
from torchrl_test.modules import TESTModel
from torchrl_test.objectives import TESTLoss
from torchrl_test.trainers.offline import (
    AUTO_COMPILE_MIN_BATCHES,
    compile_loss,
    make_offline_trainer,
    resolve_compile,
)

H, B = 4, 8
TINY = dict(embed_dim=16, num_layers=1, num_heads=2, context_length=H, ensemble_size=2, skill_heads=True,
            modality_dropout=0.1, seed=0)


@pytest.fixture(scope="module")
def steps():
    return synthetic_trajectories(3, seed=0)


def _loss(steps, mode="joint"):
    return TESTLoss(TESTModel.from_example(steps[:2], **TINY).make_actor(ensemble=True), beta=0.5, mode=mode)


def _batch(steps):
    buffer = window_replay_buffer(steps, H, B)
    buffer.set_rng(torch.Generator().manual_seed(0))
    return buffer.sample()


@pytest.mark.parametrize("mode", ["joint", "alternating"])
def test_the_compiled_region_is_one_graph(steps, mode):
    loss = _loss(steps, mode)
    torch._dynamo.reset()
    explanation = torch._dynamo.explain(loss)(_batch(steps))
    assert explanation.graph_break_count == 0, [str(b.reason) for b in explanation.break_reasons]
    assert explanation.graph_count == 1


def test_resolve_compile():
    assert resolve_compile(True, num_batches=1) and not resolve_compile(False, num_batches=10**9)
    for device in ("cpu", "cuda"):  # auto: only where a run of that length pays back the compile
        minimum = AUTO_COMPILE_MIN_BATCHES.get(device)
        assert resolve_compile("auto", num_batches=6000, device=device) == (minimum is not None and 6000 >= minimum)
    assert not resolve_compile("auto", num_batches=10**9, ddp=True)
    with pytest.raises(ValueError, match="data-parallel"):
        resolve_compile(True, num_batches=10, ddp=True)
    with pytest.raises(ValueError, match="train.compile"):
        resolve_compile("yes", num_batches=10)
    with pytest.raises(ValueError, match="train.compile"):  # refused before any data is read
        check_config({"train": {"compile": "yes"}})


@pytest.mark.slow
def test_compiled_training_gives_the_eager_losses_and_checks_the_batch_first(steps):
    batch = _batch(steps)
    runs = {}
    for compiled in (False, True):  # the same weights, batches and dropout draws
        torch.manual_seed(0)
        loss = _loss(steps)
        trainer = make_offline_trainer(loss, window_replay_buffer(steps, H, B), num_batches=3, warmup_steps=1,
                                       progress_bar=False, seed=0, compile=compiled)
        trainer.train()
        runs[compiled] = loss, {k: v.detach().clone() for k, v in loss.state_dict().items()}
    eager, compiled = runs[False][1], runs[True][1]
    for key in eager:
        torch.testing.assert_close(compiled[key], eager[key], atol=1e-5, rtol=1e-4, msg=key)
    # the compiled forward's losses equal the eager forward's (train mode: dropout drawn alike)
    loss = runs[True][0]
    fn = compile_loss(loss)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(1)
        reference = loss(batch)
        torch.manual_seed(1)
        out = fn(batch)
    for key in reference.keys():
        if key.startswith("loss_"):
            torch.testing.assert_close(out[key], reference[key], atol=1e-5, rtol=1e-4, msg=key)
    # the data-dependent checks the graph leaves out run before it
    bad = batch.clone()
    bad["skill"][0, -1] = 99
    with pytest.raises(ValueError, match="outside"):
        loss.validate(bad)
    bad = batch.clone()
    bad["next_skill"][bad["mask"]] = 99
    with pytest.raises(ValueError, match="must lie in"):
        loss.validate(bad)
    trainer = make_offline_trainer(loss, _Fixed(bad), num_batches=1, progress_bar=False, compile=True)
    with pytest.raises(ValueError, match="must lie in"):
        trainer.train()


class _Fixed:
    """A buffer that always gives one batch."""

    def __init__(self, batch):
        self.batch, self.batch_size = batch, batch.numel()

    def sample(self):
        return self.batch
