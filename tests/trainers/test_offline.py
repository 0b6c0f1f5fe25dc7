"""Offline training on torchrl's Trainer: logs, checkpoints, resume, evaluation hook."""

import os
import pathlib
import time

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_test.data import ContextWindowSampler, window_replay_buffer
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.modules import TESTModel
from torchrl_test.objectives import TESTLoss
from torchrl_test.trainers import (
    CheckpointError,
    WarmupCosine,
    load_checkpoint,
    make_logger,
    make_offline_trainer,
    save_checkpoint,
    truncate_logs,
)

H, B, BATCHES = 4, 8, 6
CONFIG = {"model": "tiny"}


@pytest.fixture(scope="module")
def steps():
    return synthetic_trajectories(3, seed=0)


def replay_buffer(steps):
    """The dataset's own window sampler over a TorchRL replay buffer, built by hand."""
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(steps.shape[0]),
        sampler=ContextWindowSampler(window=H, traj_key="episode"),
        batch_size=B * H,
    )
    buffer.extend(steps)
    return buffer


def build(
    steps, tmp_path, *, mode="joint", logger=True, evaluate=None, checkpoint_interval=0, config=CONFIG, buffer=None,
    progress=False,
):
    windows = window_replay_buffer(steps, H, B) if buffer is None else buffer
    model = TESTModel.from_example(
        steps[:2], embed_dim=16, num_layers=1, num_heads=2, context_length=H, ensemble_size=2, seed=0
    )
    loss = TESTLoss(model.make_actor(ensemble=True), mode=mode)
    trainer = make_offline_trainer(
        loss,
        windows,
        num_batches=BATCHES,
        warmup_steps=2,
        lr=1e-3,
        optim_steps_per_batch=2 if mode == "alternating" else 1,
        frames_per_batch=B * H,
        logger=make_logger("csv" if logger is True else logger, tmp_path / "logs", "run") if logger else None,
        progress_bar=progress,
        seed=0,
        checkpoint_path=tmp_path / "ckpt.pt",
        checkpoint_interval=checkpoint_interval,
        config=config,
        evaluate=evaluate,
        eval_interval=2 if evaluate else 0,
        eval_module=model,
    )
    return trainer, model


def params(model):
    return [p.detach().clone() for p in model.parameters()]


def read_csv(path):
    return [tuple(float(x) for x in line.split(",")) for line in path.read_text().splitlines()]


def test_the_progress_bar_counts_batches_from_where_the_run_is(steps, tmp_path, capsys):
    trainer, _ = build(steps, tmp_path / "full", progress=True)
    trainer.train()
    out, err = capsys.readouterr()
    assert f"{BATCHES}/{BATCHES}" in err and ("batch/s" in err or "s/batch" in err)
    assert "loss=" in err and "lr=" in err
    assert f"train: batches 0-{BATCHES} of {BATCHES} in" in out
    resumed, _ = build(steps, tmp_path / "resumed", progress=True)
    resumed.collector.batches_done = 3  # as load_checkpoint leaves a run stopped after 3 batches
    resumed.train()
    out, err = capsys.readouterr()
    assert f"3/{BATCHES}" in err and f"train: batches 3-{BATCHES} of {BATCHES} in" in out


def test_short_run_writes_logs_and_a_checkpoint(steps, tmp_path):
    trainer, model = build(steps, tmp_path, mode="alternating")
    before = params(model)
    trainer.train()
    assert trainer.collector.batches_done == BATCHES
    scalars = tmp_path / "logs" / "run" / "scalars"
    for name in ("loss_stm", "loss_nll", "skill_accuracy", "lr", "grad_norm", "optim_steps"):
        assert len(read_csv(scalars / f"{name}.csv")) == BATCHES, name
    assert read_csv(scalars / "optim_steps.csv")[-1][1] == 2 * BATCHES  # two steps per batch
    payload = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    assert payload["format"] == "torchrl_test.trainer_checkpoint"
    state = payload["trainer"]
    assert {"loss_module", "optimizer", "collector", "lr_scheduler", "state"} <= set(state)
    assert state["collector"]["batches_done"] == BATCHES
    assert state["lr_scheduler"]["scheduler"]["last_epoch"] == 2 * BATCHES
    assert not all(torch.equal(a, b) for a, b in zip(before, params(model), strict=True))


def _stop_after(trainer, batches):
    def stop():
        if trainer.collector.batches_done >= batches:
            trainer.request_stop("interrupted")

    trainer.register_op("post_steps", stop)


@pytest.mark.parametrize("source", ["window_replay_buffer", "replay_buffer"])
def test_resume_continues_the_uninterrupted_curve(steps, tmp_path, source):
    def buffer():
        return replay_buffer(steps) if source == "replay_buffer" else None

    full, full_model = build(steps, tmp_path / "full", buffer=buffer())
    full.train()

    first, _ = build(steps, tmp_path / "split", buffer=buffer())
    _stop_after(first, 3)
    first.train()  # stops after 3 batches; the shutdown hook saves the checkpoint
    assert first.collector.batches_done == 3
    resumed, resumed_model = build(steps, tmp_path / "split", buffer=buffer())
    load_checkpoint(resumed, tmp_path / "split" / "ckpt.pt", CONFIG)
    assert resumed.collector.batches_done == 3
    resumed.train()
    assert resumed.collector.batches_done == BATCHES
    for a, b in zip(params(full_model), params(resumed_model), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    full_curve = read_csv(tmp_path / "full" / "logs" / "run" / "scalars" / "loss_nll.csv")
    split_curve = read_csv(tmp_path / "split" / "logs" / "run" / "scalars" / "loss_nll.csv")
    assert [v for _, v in split_curve] == pytest.approx([v for _, v in full_curve], abs=1e-6)


def test_bad_checkpoints_are_refused(steps, tmp_path):
    trainer, _ = build(steps, tmp_path, logger=False)
    save_checkpoint(trainer, tmp_path / "ckpt.pt", CONFIG)
    other, _ = build(steps, tmp_path / "other", logger=False, config={"model": "large"})
    with pytest.raises(CheckpointError, match="another configuration"):
        load_checkpoint(other, tmp_path / "ckpt.pt", {"model": "large"})
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="not a torchrl_test checkpoint"):
        load_checkpoint(trainer, junk, CONFIG)
    torch.save({"weights": torch.zeros(2)}, tmp_path / "plain.pt")
    with pytest.raises(CheckpointError, match="header"):
        load_checkpoint(trainer, tmp_path / "plain.pt", CONFIG)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(trainer, tmp_path / "missing.pt", CONFIG)


def test_evaluation_hook_logs_without_changing_training(steps, tmp_path):
    calls = []

    def evaluate():
        calls.append(torch.is_grad_enabled())
        torch.rand(100)  # consumes randomness: must not shift the training curve
        return {"success_rate": 0.5}

    with_eval, model_a = build(steps, tmp_path / "a", evaluate=evaluate)
    with_eval.train()
    plain, model_b = build(steps, tmp_path / "b", logger=False)
    plain.train()
    assert calls == [False] * (BATCHES // 2)
    assert len(read_csv(tmp_path / "a" / "logs" / "run" / "scalars" / "eval" / "success_rate.csv")) == BATCHES // 2
    for a, b in zip(params(model_a), params(model_b), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)



def test_a_checkpoint_follows_every_row_its_batch_logs(steps, tmp_path, monkeypatch):
    """Killed just after the checkpoint of batch 2 (where an evaluation also runs): the batch's
    evaluation row is already written, so resuming from that checkpoint loses no row."""
    from torchrl_test.trainers import offline

    save = offline.save_checkpoint

    def save_then_die(*args, **kwargs):
        save(*args, **kwargs)
        raise KeyboardInterrupt("killed")

    trainer, _ = build(steps, tmp_path, evaluate=lambda: {"success_rate": 0.5}, checkpoint_interval=2)
    monkeypatch.setattr(offline, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        trainer.train()
    state = torch.load(tmp_path / "ckpt.pt", weights_only=True)["trainer"]
    assert state["collector"]["batches_done"] == 2
    rows = read_csv(tmp_path / "logs" / "run" / "scalars" / "eval" / "success_rate.csv")
    assert rows == [(state["state"]["collected_frames"], 0.5)]



@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="names each fsynced descriptor through /proc")
def test_a_checkpoint_is_written_once_the_rows_before_it_are_on_disk(steps, tmp_path, monkeypatch):
    fsync, replace = os.fsync, os.replace
    events = []

    def recording_fsync(fd):
        events.append(("fsync", pathlib.Path(os.readlink(f"/proc/self/fd/{fd}"))))
        return fsync(fd)

    def recording_replace(src, dst, *args, **kwargs):
        replace(src, dst, *args, **kwargs)
        events.append(("replace", pathlib.Path(dst).resolve()))

    trainer, _ = build(steps, tmp_path, checkpoint_interval=2)
    monkeypatch.setattr(os, "fsync", recording_fsync)
    monkeypatch.setattr(os, "replace", recording_replace)
    trainer.train()
    monkeypatch.undo()
    checkpoint, log = (tmp_path / "ckpt.pt").resolve(), (tmp_path / "logs" / "run" / "scalars" / "loss_nll.csv").resolve()
    synced, saves = False, 0
    for kind, path in events:
        if kind == "fsync" and path == log:
            synced = True
        elif kind == "replace" and path == checkpoint:
            assert synced, f"checkpoint {saves + 1} renamed before {log.name} was fsynced"
            synced, saves = False, saves + 1
    assert saves == BATCHES // 2 + 1  # every 2 batches, and at the end

def test_a_resumed_run_has_one_tensorboard_scalar_per_step(steps, tmp_path):
    """Killed after batch 3 (checkpoint at batch 2) with batch 3's events on disk, resumed: TensorBoard
    reads one scalar per step, the uninterrupted run's."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def scalars(run):
        events = EventAccumulator(str(run / "logs" / "run"))
        events.Reload()
        return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}

    full, _ = build(steps, tmp_path / "full", logger="tensorboard")
    full.train()
    full.logger.experiment.close()
    killed, _ = build(steps, tmp_path / "split", logger="tensorboard", checkpoint_interval=2)

    def die_at_batch_3():
        if killed.collector.batches_done == 3:
            raise KeyboardInterrupt("killed")

    killed.register_op("post_steps", die_at_batch_3)
    with pytest.raises(KeyboardInterrupt):
        killed.train()
    frames = B * H
    killed.logger.flush()  # the worst case: the steps past the checkpoint reached the disk too
    assert [s for s, _ in scalars(tmp_path / "split")["loss_nll"]] == [frames, 2 * frames, 3 * frames]
    time.sleep(1.1)  # a later process: its event files sort after the killed one's
    resumed, _ = build(steps, tmp_path / "split", logger="tensorboard", checkpoint_interval=2)
    load_checkpoint(resumed, tmp_path / "split" / "ckpt.pt", CONFIG)
    assert resumed.collected_frames == 2 * frames and truncate_logs(resumed.logger, resumed.collected_frames) == []
    resumed.train()
    resumed.logger.experiment.close()
    got, want = scalars(tmp_path / "split"), scalars(tmp_path / "full")
    assert "loss_nll" in want and got.keys() == want.keys()
    for tag, values in want.items():
        assert [s for s, _ in values] == [frames * (i + 1) for i in range(BATCHES)], tag
        assert got[tag] == values, tag

def test_loggers_and_schedule():
    with pytest.raises(ValueError, match="unknown logger"):
        make_logger("stdout", "logs", "run")
    for backend, module in (("tensorboard", "tensorboard"), ("wandb", "wandb")):
        try:
            __import__(module)
        except ImportError:
            with pytest.raises(ImportError, match="pip install"):
                make_logger(backend, "logs", "run")
    schedule = WarmupCosine(warmup_steps=4, total_steps=10, min_ratio=0.2)
    values = [schedule(s) for s in range(12)]
    assert values[:4] == [0.25, 0.5, 0.75, 1.0] and values[-1] == pytest.approx(0.2)
    assert all(a >= b for a, b in zip(values[3:], values[4:], strict=False))
