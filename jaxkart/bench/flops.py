"""The flops part: the FLOPs of the compiled end-to-end train step (XLA's cost analysis), the
FLOP/s it achieves, and this machine's f32 matrix-multiply peak (square jnp.dot) measured here."""

from __future__ import annotations

import statistics

from jaxkart.bench.settings import Settings
from jaxkart.bench.timing import timed
from jaxkart.bench.train import bench_jax_train


def matmul_peak(n: int, repeats: int = 10) -> dict:
    """f32 [n, n] @ [n, n] with jnp.dot: the best and median FLOP/s (2 n^3 per product)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    dot = jax.jit(jnp.dot)
    times = timed(lambda: dot(a, b).block_until_ready(), 2, repeats)
    flops = 2.0 * n ** 3
    return {"n": n, "flops_per_product": flops, "seconds_all": times,
            "peak_flops_per_s": flops / min(times),
            "median_flops_per_s": flops / statistics.median(times)}


def part_flops(s: Settings) -> dict:
    peak = matmul_peak(s.matmul_n, s.matmul_repeats)
    (step,) = bench_jax_train(s.model, False, s.batch, s.time, s.repeats, s.warmup,
                              cost_analysis=True)
    achieved = step["flops_per_step"] / step["step_s_median"]
    return {"train_step_flops": step["flops_per_step"], "train_step_s_median":
            step["step_s_median"], "achieved_flops_per_s": achieved,
            "matmul": peak, "fraction_of_matmul_peak": achieved / peak["peak_flops_per_s"]}
