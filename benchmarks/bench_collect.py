"""Collection throughput (1 and 2 workers), bytes per step, load time and peak memory.

``python -m benchmarks.bench_collect`` collects 200 square-table segments with 1 and with 2
worker processes, each run in a fresh child process so that its peak resident memory (the
collecting process and, separately, its largest worker) is its own; ``--segments 200 2000``
adds the paper-sized dataset (about 3 minutes on 2 cores). Scaling efficiency is the 2-worker
rate over twice the 1-worker rate, end to end (worker start-up included) and in the steady state
(from the first finished episode on). Peak memory is reported as the peak resident set
(``ru_maxrss``, which includes the memmap pages the process touched) and as the peak anonymous
resident memory (what the process owns in RAM). Sampling is timed with one intra-op thread.
Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchmarks.common import report


class _AnonPeak:
    """Peak anonymous resident memory (Linux ``RssAnon``): RAM the process owns, not counting the
    memmap's file pages, which the kernel can write back and drop."""

    def __init__(self, interval: float = 0.02):
        self.peak_kib, self._stop = 0, threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval,), daemon=True)

    def _sample(self) -> None:
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("RssAnon:"):
                    self.peak_kib = max(self.peak_kib, int(line.split()[1]))
        except OSError:
            pass

    def _run(self, interval: float) -> None:
        while not self._stop.wait(interval):
            self._sample()

    def __enter__(self):
        self._sample()
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self._sample()


def _one_run(path: str, segments: int, workers: int) -> dict:
    """Collect in this process; figures of the run (called in a child process)."""
    from torchrl_test.data import collect_dataset, load_dataset, read_manifest

    start = time.perf_counter()
    with _AnonPeak() as anon:
        collect_dataset(path, num_segments=segments, num_workers=workers, seed=0, progress=False)
    seconds = time.perf_counter() - start
    manifest = read_manifest(path)
    session = manifest["sessions"][-1]
    counts = manifest["counts"]
    rss_collect = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    rss_workers = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    loads = []
    for verify in (False, True):
        t = time.perf_counter()
        rb = load_dataset(path, verify=verify)
        loads.append(time.perf_counter() - t)
    import torch

    # One intra-op thread: on a loaded 2-core machine the default pool's wake-ups dominate
    # (about 7 ms per key of 4096+ elements); a training loop would run with the same setting.
    torch.set_num_threads(1)
    rb = load_dataset(path, verify=False, batch_size=256)
    rb.sample()
    t = time.perf_counter()
    for _ in range(20):
        rb.sample()
    sample_ms = (time.perf_counter() - t) / 20 * 1e3
    steady_s = session["seconds"] - session["first_episode_seconds"]
    return {
        "segments": counts["segments"], "episodes": counts["episodes"], "steps": counts["steps"],
        "workers": workers, "seconds": seconds,
        "episodes_per_min": 60 * counts["episodes"] / seconds,
        "segments_per_min": 60 * counts["segments"] / seconds,
        "steady_episodes_per_min": 60 * (counts["episodes"] - 1) / max(1e-9, steady_s),
        "first_episode_s": session["first_episode_seconds"],
        "success_rate": counts["success_rate"], "mean_steps": counts["mean_steps"],
        "bytes_per_step": manifest["storage"]["bytes"] / counts["steps"],
        "dataset_mib": manifest["storage"]["bytes"] / 2**20,
        "load_s": loads[0], "load_verify_s": loads[1], "sample_256_ms": sample_ms,
        "peak_rss_mib": rss_collect, "peak_rss_anon_mib": anon.peak_kib / 1024.0,
        "peak_rss_worker_mib": rss_workers if workers > 1 else None,
        "checksum": manifest["checksums"]["sha256"],
    }


def _run_in_child(segments: int, workers: int, root: Path) -> dict:
    path = root / f"seg{segments}_w{workers}"
    code = ("import json, sys; from benchmarks.bench_collect import _one_run; "
            f"print(json.dumps(_one_run({str(path)!r}, {segments}, {workers})))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, nargs="+", default=[200])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args(argv)
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for segments in args.segments:
            for workers in args.workers:
                runs[f"{segments}seg_{workers}w"] = _run_in_child(segments, workers, Path(tmp))
    figures = {"runs": runs}
    for segments in args.segments:
        one, two = runs.get(f"{segments}seg_1w"), runs.get(f"{segments}seg_2w")
        if one and two:
            figures[f"scaling_efficiency_{segments}seg"] = two["episodes_per_min"] / (2 * one["episodes_per_min"])
            figures[f"steady_scaling_efficiency_{segments}seg"] = (
                two["steady_episodes_per_min"] / (2 * one["steady_episodes_per_min"]))
            figures[f"same_checksum_1w_2w_{segments}seg"] = one["checksum"] == two["checksum"]
    report("collect", **figures)


if __name__ == "__main__":
    main()
