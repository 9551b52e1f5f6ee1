"""Wall-clock timing shared by the benchmark's parts."""

from __future__ import annotations

import time


def timed(fn, warmup: int, repeats: int) -> list[float]:
    """Seconds of each of `repeats` calls of fn(), after `warmup` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def latency_stats(latencies) -> dict:
    """Median and 99th percentile in ms of latencies in seconds."""
    import numpy as np

    ms = 1e3 * np.asarray(latencies)
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "n": int(len(ms))}
