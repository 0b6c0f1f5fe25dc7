"""Sampling + hindsight relabeling of a [B, H] window batch, against TorchRL's own samplers.

Same memmap storage, same run:

- ``window_relabel``: :class:`ContextWindowSampler` + :class:`HindsightRelabel` (the training path);
- ``window``: :class:`ContextWindowSampler` alone (so the relabel cost is the difference);
- ``slice``: a plain :class:`~torchrl.data.SliceSampler` sample of the same ``B * H`` steps;
- ``her``: :class:`~torchrl.data.HERReplayBuffer` relabeling ``B * H`` independent transitions;
- ``train_step``: one optimiser step of the TEST model (``torchrl_test.modules.TESTModel`` +
  ``torchrl_test.objectives.TESTLoss``) on such a batch, when those modules are importable.

Run from the repository root: ``python -m benchmarks.bench_relabel`` (``--help`` for sizes).
"""

from __future__ import annotations

import argparse
import tempfile

import torch
from torchrl.data import HERReplayBuffer, LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer

from benchmarks.common import peak_rss_mib, report, time_call
from torchrl_test.data.samplers import ContextWindowSampler
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.transforms import GoalConditionedReward, HindsightRelabel


def _buffer(data, scratch, sampler, batch_size, cls=TensorDictReplayBuffer, **kwargs):
    rb = cls(
        storage=LazyMemmapStorage(data.shape[0], scratch_dir=scratch),
        sampler=sampler,
        batch_size=batch_size,
        generator=torch.Generator().manual_seed(0),
        **kwargs,
    )
    rb.extend(data)
    return rb


def _train_step(batch):
    """A closure running one training step of the TEST model on ``batch``, or None if unavailable."""
    try:
        from torchrl_test.modules import TESTModel
        from torchrl_test.objectives import TESTLoss
    except ImportError:
        return None
    model = TESTModel.from_example(batch, seed=0)
    loss = TESTLoss(model.make_actor(ensemble=True))
    optim = torch.optim.Adam(loss.parameters(), lr=1e-4)
    model.train()

    def step():
        out = loss(batch.copy())
        total = sum(v for k, v in out.items() if k.startswith("loss_") and v.requires_grad)
        optim.zero_grad()
        total.backward()
        optim.step()

    return step


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--batch", type=int, default=64, help="windows per batch")
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    B, H = args.batch, args.window
    data = synthetic_trajectories(args.episodes, max_segment_length=2 * H, seed=0)
    reward = GoalConditionedReward()

    def her_reward(td):
        return reward.reward(td["next", "state", "achieved"], td["goal"], td["skill"])

    with tempfile.TemporaryDirectory() as scratch:
        relabel = HindsightRelabel("future", relabel_ratio=0.8, seed=0)
        window_relabel = _buffer(data, f"{scratch}/a", ContextWindowSampler(H), B * H, transform=relabel)
        window = _buffer(data, f"{scratch}/b", ContextWindowSampler(H), B * H)
        plain = _buffer(
            data,
            f"{scratch}/c",
            SliceSampler(slice_len=H, traj_key="segment", cache_values=True, strict_length=False, pad_output=True),
            B * H,
        )
        her = _buffer(
            data,
            f"{scratch}/d",
            None,
            B * H,
            cls=HERReplayBuffer,
            reward_fn=her_reward,
            her_ratio=0.8,
            strategy="future",
            goal_key="goal",
            achieved_goal_key=("next", "state", "achieved"),
        )
        timings = {
            name: time_call(rb.sample, repeat=args.repeat, warmup=2)
            for name, rb in (("window_relabel", window_relabel), ("window", window), ("slice", plain), ("her", her))
        }
        batch = window_relabel.sample()
        step = _train_step(batch)
        if step is not None:
            timings["train_step"] = time_call(step, repeat=max(3, args.repeat // 4), warmup=1)

    med = {k: v["median_s"] for k, v in timings.items()}
    ratios = {
        "window_relabel_over_slice": med["window_relabel"] / med["slice"],
        "window_relabel_over_her": med["window_relabel"] / med["her"],
        "relabel_share_of_window_relabel": (med["window_relabel"] - med["window"]) / med["window_relabel"],
    }
    if "train_step" in med:
        ratios["window_relabel_over_train_step"] = med["window_relabel"] / med["train_step"]
    report(
        "bench_relabel",
        steps=data.shape[0],
        batch=[B, H],
        threads=args.threads,
        timings_s=timings,
        ratios=ratios,
        goal_met=ratios.get("window_relabel_over_train_step", float("nan")) <= 0.10,
        train_step_measured="train_step" in med,
        peak_rss_mib=peak_rss_mib(),
    )


if __name__ == "__main__":
    main()
