"""Training throughput of TEST through our modules + loss + torchrl Trainer vs a plain PyTorch loop.

``python -m benchmarks.bench_train`` prints one JSON line:

- ``trainer_samples_per_s`` / ``plain_samples_per_s``: windows per second of a full training step
  (forward, loss, backward, gradient clipping, AdamW, LR schedule) on the same model and the same
  batch, at the default recipe configuration; ``slowdown`` is their ratio (goal: <= 1.05);
- ``decision_latency_ms``: median time of one deterministic action from a single context of 10
  steps (CPU, no grad) through the TorchRL actor (goal: <= 2 ms), with the default number of
  threads and with one (``decision_latency_1thread_ms``);
- ``compiled_samples_per_s``: the same Trainer step with the losses computed by ``torch.compile``
  (``make_offline_trainer(compile=True)``, the batch validated eagerly first), after its compile;
  ``compiled_over_eager`` is its ratio to ``trainer_samples_per_s`` (the goal: >= 2),
  ``compile_s`` the compile's wall time on an empty inductor cache (the first steps' time beyond
  their steady cost), ``break_even_batches`` the run length from which compiling saves time
  (none when it is not faster), and ``compiled_loss_rel_error`` how far the compiled losses are
  from the eager ones on the same batch and weights (the compile takes minutes: ``--no-compile``
  skips this variant);
- ``peak_rss_mib``: peak resident memory of the process after training;
- ``load_average``: the machine's 1-minute load when the run ended (timings on a shared machine
  are only comparable at similar load).
"""

from __future__ import annotations

import argparse
import atexit
import os
import shutil
import statistics
import tempfile
import time

# a cold compile is measured (inductor caches compiled graphs on disk across processes): an empty
# cache of this process's own, removed at exit
if "TORCHINDUCTOR_CACHE_DIR" not in os.environ:
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="bench_train_inductor_")
    atexit.register(shutil.rmtree, os.environ["TORCHINDUCTOR_CACHE_DIR"], ignore_errors=True)

import torch
import torch.nn.functional as F
from torchrl.modules import IndependentNormal

from benchmarks.common import peak_rss_mib, report, time_call
from recipes.utils import load_config
from torchrl_test.data import window_replay_buffer
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.modules import TESTModel
from torchrl_test.objectives import TESTLoss
from torchrl_test.trainers import WarmupCosine, make_offline_trainer, make_optimizer
from torchrl_test.trainers.offline import compile_loss

# The recipes' defaults (recipes/config/training.yaml: TEST's network, the windows of a batch).
_TRAINING = load_config("training")
MODEL = dict(_TRAINING["models"]["test"])
CONTEXT, BATCH = int(_TRAINING["data"]["context_length"]), int(_TRAINING["data"]["batch_size"])


class _SameBatch:
    """A buffer that always returns the same batch (both loops then train on identical data)."""

    def __init__(self, batch):
        self.batch = batch
        self.batch_size = batch.numel()  # steps per sample, as window_replay_buffer's: what the Trainer counts

    def sample(self):
        return self.batch


def _model(example):
    return TESTModel.from_example(example, context_length=CONTEXT, seed=0, **MODEL)


def trainer_run(batch, steps: int, functional: bool, loss=None, compile: bool = False):
    loss = loss if loss is not None else TESTLoss(_model(batch).make_actor(ensemble=True), functional=functional)
    trainer = make_offline_trainer(
        loss, _SameBatch(batch), num_batches=steps, warmup_steps=200, progress_bar=False, seed=0, compile=compile
    )
    return trainer.train


def compiled_loss_error(loss, batch) -> float:
    """Largest relative difference of the compiled losses from the eager ones (same batch, weights, seed)."""
    compiled = compile_loss(loss)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        eager = loss(batch)
        torch.manual_seed(0)
        out = compiled(batch)
    return max(float(((out[k] - eager[k]).abs() / eager[k].abs().clamp_min(1e-6)).detach()) for k in eager.keys()
               if k.startswith("loss_"))


def plain_run(batch, steps: int):
    model = _model(batch)
    optimizer = make_optimizer(model, lr=3e-4, weight_decay=0.1, betas=(0.9, 0.95))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(200, steps, 0.1))
    mask = batch["mask"]

    def run():
        for _ in range(steps):
            out = model(batch.copy())
            members = IndependentNormal(out["ensemble", "loc"], out["ensemble", "scale"])
            nll = -members.log_prob(batch["action"].unsqueeze(-2)).mean(-1)
            entropy = members.entropy().mean(-1)
            ce = F.cross_entropy(out["skill_logits"][mask], batch["next_skill"][mask])
            loss = nll[mask].mean() - 0.01 * entropy[mask].mean() + ce
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            optimizer.zero_grad()
            scheduler.step()

    return run


def decision_latency(batch, repeat: int) -> dict:
    model = _model(batch).eval()
    actor = model.make_actor()
    window = batch[:1].clone()
    samples = []
    with torch.inference_mode():
        for _ in range(20):
            actor(window.copy())
        for _ in range(repeat):
            start = time.perf_counter()
            actor(window.copy())["action"][:, -1]
            samples.append(time.perf_counter() - start)
    return {"median_ms": 1e3 * statistics.median(samples), "p90_ms": 1e3 * sorted(samples)[int(0.9 * repeat)]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10, help="training steps per timing")
    parser.add_argument("--repeat", type=int, default=5, help="timings per variant (interleaved)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled variant")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    windows = window_replay_buffer(synthetic_trajectories(64, seed=0), CONTEXT, BATCH)
    windows.set_rng(torch.Generator().manual_seed(0))
    batch = windows.sample()

    variants = {
        "plain": lambda: plain_run(batch, args.steps),
        "trainer": lambda: trainer_run(batch, args.steps, functional=True),
        "trainer_nonfunctional": lambda: trainer_run(batch, args.steps, functional=False),
    }
    compiled = {}
    if not args.no_compile:  # one loss, compiled once: each timing is a new Trainer over it
        loss = TESTLoss(_model(batch).make_actor(ensemble=True))
        start = time.perf_counter()
        trainer_run(batch, args.steps, True, loss=loss, compile=True)()
        compiled["first_s"] = time.perf_counter() - start
        variants["compiled"] = lambda: trainer_run(batch, args.steps, True, loss=loss, compile=True)
    timings = {name: [] for name in variants}
    for _ in range(args.repeat):  # interleave the variants so machine load hits all alike
        for name, build in variants.items():
            fn = build()
            timings[name].append(time_call(fn, repeat=1, warmup=0)["median_s"] / args.steps)
    per_step = {name: statistics.median(t) for name, t in timings.items()}
    best = {name: min(t) for name, t in timings.items()}  # least disturbed by other load
    if compiled:
        eager, fast = per_step["trainer"], per_step["compiled"]
        compiled.update(
            compiled_samples_per_s=BATCH / fast,
            compiled_over_eager=eager / fast,
            compile_s=max(0.0, compiled["first_s"] - args.steps * fast),
            compiled_loss_rel_error=compiled_loss_error(loss, batch),
        )
        compiled["break_even_batches"] = (round(compiled["compile_s"] / (eager - fast)) if eager > fast else None)
    latency = decision_latency(batch, repeat=200)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a single small forward pass: one thread avoids synchronisation
    latency_1 = decision_latency(batch, repeat=200)
    torch.set_num_threads(threads)
    report(
        "bench_train",
        batch_size=BATCH,
        context_length=CONTEXT,
        model=MODEL,
        parameters=sum(p.numel() for p in _model(batch).parameters()),
        threads=torch.get_num_threads(),
        plain_samples_per_s=BATCH / per_step["plain"],
        trainer_samples_per_s=BATCH / per_step["trainer"],
        trainer_nonfunctional_samples_per_s=BATCH / per_step["trainer_nonfunctional"],
        slowdown=per_step["trainer"] / per_step["plain"],
        slowdown_nonfunctional=per_step["trainer_nonfunctional"] / per_step["plain"],
        slowdown_best=best["trainer"] / best["plain"],
        **{k: v for k, v in compiled.items() if k != "first_s"},
        step_ms={name: 1e3 * t for name, t in per_step.items()},
        step_ms_all={name: [round(1e3 * x, 1) for x in t] for name, t in timings.items()},
        decision_latency_ms=latency["median_ms"],
        decision_latency_p90_ms=latency["p90_ms"],
        decision_latency_1thread_ms=latency_1["median_ms"],
        load_average=os.getloadavg()[0],
        peak_rss_mib=peak_rss_mib(),
    )


if __name__ == "__main__":
    main()
