"""Helpers shared by the benchmarks: repeatable timing and one JSON line of results."""

from __future__ import annotations

import json
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable


def time_call(fn: Callable[[], object], *, repeat: int = 5, number: int = 1, warmup: int = 1) -> dict:
    """Median and spread of ``repeat`` timings of ``number`` calls of ``fn`` (seconds per call)."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(number):
            fn()
        samples.append((time.perf_counter() - start) / number)
    return {
        "median_s": statistics.median(samples),
        "min_s": min(samples),
        "max_s": max(samples),
        "repeat": repeat,
        "number": number,
    }


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far, in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def report(benchmark: str, **figures) -> None:
    """Print one JSON line with the benchmark's raw figures and ratios."""
    figures = {"benchmark": benchmark, "python": platform.python_version(), **figures}
    json.dump(figures, sys.stdout, sort_keys=False, default=float)
    sys.stdout.write("\n")
    sys.stdout.flush()
