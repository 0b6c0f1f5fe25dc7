"""Data-parallel training: 2 gloo ranks on CPU match one process on the combined batch; resume."""

import os
import pathlib
import socket
import subprocess
import sys

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as tmp_mp
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_test.data import ContextWindowSampler
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.methods import read_checkpoint
from torchrl_test.modules import TESTModel
from torchrl_test.objectives import TESTLoss
from torchrl_test.trainers import load_checkpoint, make_offline_trainer
from torchrl_test.trainers.distributed import (
    average_gradients,
    distributed_context,
    init_distributed,
)

H, B, BATCHES, WORLD = 4, 6, 4, 2
ROOT = pathlib.Path(__file__).resolve().parents[2]


def every_window(steps):
    """The ``[N, H]`` windows of the dataset, the one ending at each step, in order."""
    sampler = ContextWindowSampler(window=H, traj_key="episode", without_replacement=True, shuffle=False)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(steps.shape[0]), sampler=sampler,
                                    batch_size=steps.shape[0] * H)
    buffer.extend(steps)
    return buffer.sample()


def combined_batches(seed=0):
    """BATCHES batches of WORLD * B windows with no padding (the ranks' masked means then
    average to the combined batch's)."""
    steps = synthetic_trajectories(3, seed=0)
    windows = every_window(steps)
    full = windows[windows["mask"].all(-1)]
    g = torch.Generator().manual_seed(seed)
    return steps, [full[torch.randint(full.shape[0], (WORLD * B,), generator=g)] for _ in range(BATCHES)]


class FixedBatches:
    """A 'buffer' whose sample() hands out given batches in order."""

    def __init__(self, batches):
        self.batches, self.i = batches, 0
        self.batch_size, self.context_length = batches[0].shape

    def sample(self):
        self.i += 1
        return self.batches[self.i - 1]


def make_loss(steps):
    model = TESTModel.from_example(steps[:2], embed_dim=16, num_layers=1, num_heads=2, context_length=H,
                                   ensemble_size=2, dropout=0.0, modality_dropout=0.0, seed=0)
    return TESTLoss(model.make_actor(ensemble=True), mode="alternating")


def make_trainer(loss, buffer, num_batches, **kwargs):
    return make_offline_trainer(loss, buffer, num_batches=num_batches, warmup_steps=1, lr=1e-2,
                                optim_steps_per_batch=2, progress_bar=False, seed=0, **kwargs)


def train(loss, buffer, num_batches, stop_after=None, **kwargs):
    trainer = make_trainer(loss, buffer, num_batches, **kwargs)
    if stop_after is not None:  # an interrupted run: its shutdown hook writes the checkpoint
        def stop():
            if trainer.collector.batches_done >= stop_after:
                trainer.request_stop("interrupted")

        trainer.register_op("post_steps", stop)
    trainer.train()
    return trainer


def sharded_buffer(steps, rank):
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(steps.shape[0]),
        sampler=ContextWindowSampler(window=H, traj_key="episode", num_shards=WORLD, shard=rank),
        batch_size=B * H,
    )
    buffer.extend(steps)
    return buffer


def params(loss):
    return {k: v.detach().clone() for k, v in loss.state_dict().items() if v.is_floating_point()}


def _worker(rank, out_dir, port):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(WORLD),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = init_distributed("auto", device="cpu")
    assert ctx.backend == "gloo" and ctx.world_size == WORLD
    out = pathlib.Path(out_dir)
    # 1. fixed batches: this rank's half of each combined batch.
    steps, batches = combined_batches()
    loss = make_loss(steps)
    train(loss, FixedBatches([b[rank * B:(rank + 1) * B] for b in batches]), BATCHES)
    # 2. sampled shards, straight vs checkpointed at half way and resumed.
    straight = make_loss(steps)
    train(straight, sharded_buffer(steps, rank), BATCHES)
    first = make_loss(steps)
    train(first, sharded_buffer(steps, rank), BATCHES, stop_after=BATCHES // 2, checkpoint_path=out / "ckpt.pt")
    resumed = make_loss(steps)
    trainer = make_trainer(resumed, sharded_buffer(steps, rank), BATCHES, checkpoint_path=out / "ckpt.pt")
    load_checkpoint(trainer, out / "ckpt.pt")
    assert trainer.collector.batches_done == BATCHES // 2
    trainer.train()
    torch.save({"fixed": params(loss), "straight": params(straight), "resumed": params(resumed)},
               out / f"rank{rank}.pt")
    dist.destroy_process_group()


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    tmp_mp.spawn(_worker, args=(str(out), free_port()), nprocs=WORLD, join=True)
    return out, [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]


def test_two_ranks_match_one_process_on_the_combined_batch(two_ranks):
    _, ranks = two_ranks
    steps, batches = combined_batches()
    loss = make_loss(steps)
    before = params(loss)
    train(loss, FixedBatches(batches), BATCHES)
    single = params(loss)
    assert any(not torch.equal(before[k], single[k]) for k in single)  # it did train
    for r in ranks:
        assert r["fixed"].keys() == single.keys()
        # 8 Adam steps at lr 1e-2 move parameters by up to 5e-2; float summation order differs
        # between the two reductions and Adam's normalization amplifies it on near-zero gradients
        # to a few 1e-5. A rank that skipped the averaging would be off by the size of an update.
        for k in single:
            torch.testing.assert_close(r["fixed"][k], single[k], rtol=1e-4, atol=1e-4, msg=k)


def test_ranks_stay_in_step_and_resume_exactly(two_ranks):
    out, ranks = two_ranks
    for k in ranks[0]["straight"]:
        torch.testing.assert_close(ranks[1]["straight"][k], ranks[0]["straight"][k], rtol=0, atol=0, msg=k)
        torch.testing.assert_close(ranks[0]["resumed"][k], ranks[0]["straight"][k], rtol=1e-5, atol=1e-6, msg=k)
    payload = torch.load(out / "ckpt.pt", weights_only=True)  # the resumed run's final checkpoint
    assert [r["collector"]["batches_done"] for r in payload["ranks"]] == [BATCHES] * WORLD
    states = [r["collector"]["generator"] for r in payload["ranks"]]
    assert not torch.equal(states[0], states[1])  # each rank its own sampling stream
    steps, _ = combined_batches()  # a 2-rank checkpoint also loads in one process, as rank 0
    single = make_trainer(make_loss(steps), sharded_buffer(steps, 0), BATCHES)
    load_checkpoint(single, out / "ckpt.pt")
    assert single.collector.batches_done == BATCHES
    assert torch.equal(single.collector.generator.get_state(), states[0])


def test_shards_split_the_window_ends():
    steps = synthetic_trajectories(2, seed=0)
    ends = []
    for shard in range(3):
        sampler = ContextWindowSampler(window=H, traj_key="episode", without_replacement=True,
                                       num_shards=3, shard=shard)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(steps.shape[0]), sampler=sampler, batch_size=H)
        rb.extend(steps)
        mine = torch.cat([rb.sample()["index"].reshape(-1, H)[:, -1] for _ in range(len(range(shard, steps.shape[0], 3)))])
        assert bool((mine % 3 == shard).all())
        ends.append(mine)
    assert sorted(torch.cat(ends).tolist()) == list(range(steps.shape[0]))
    with pytest.raises(ValueError, match="shard"):
        ContextWindowSampler(window=H, num_shards=2, shard=2)


def test_single_process_is_a_world_of_one():
    ctx = init_distributed()
    assert (ctx.rank, ctx.world_size, ctx.enabled) == (0, 1, False)
    assert distributed_context() == ctx
    with pytest.raises(ValueError, match="backend"):
        init_distributed("mpi")
    p = torch.nn.Parameter(torch.zeros(2))
    average_gradients([p])
    assert p.grad is None
    steps, _ = combined_batches()
    with pytest.raises(RuntimeError, match="torchrun"):
        make_offline_trainer(make_loss(steps), sharded_buffer(steps, 0), num_batches=1, ddp=True, progress_bar=False)


@pytest.mark.slow
def test_torchrun_recipe_trains_and_resumes(tmp_path):
    common = [f"run_dir={tmp_path}", "device=cpu", "dataset=synthetic", "dataset.num_episodes=3",
              "data.context_length=4", "data.batch_size=4", "models.test.embed_dim=16", "models.test.num_layers=1",
              "models.test.num_heads=2", "models.test.ensemble_size=2", "optim.warmup_steps=1", "progress=false",
              "logger.log_interval=1"]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port", str(free_port()),
           "-m", "recipes.train"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for overrides in (["train.num_batches=2"], ["train.num_batches=3"]):  # the rerun resumes
        done = subprocess.run([*cmd, *common, *overrides], cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
    payload = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert [r["collector"]["batches_done"] for r in payload["ranks"]] == [3, 3]
    assert read_checkpoint(tmp_path / "policy.pt")["train"]["world_size"] == 2  # rank 0 writes the policy
    rows = (tmp_path / "logs" / "test" / "scalars" / "loss_nll.csv").read_text().splitlines()
    assert len(rows) == 3  # rank 0 alone logs: one row per batch
