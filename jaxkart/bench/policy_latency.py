"""The policy part: latency per action (median, p99) at chosen steps of an episode, for the
jitted kv-cache policy (whole-episode context), the K-window policy, and the reference's
approach (`policy.NaivePolicy`: rerun the whole history every step); then what a kv-cache action
cannot avoid. It runs with POLICY_XLA_FLAGS (single-threaded), as evaluate.py's workers do."""

from __future__ import annotations

import os
import statistics
import time

from jaxkart.bench.settings import Settings, model_config
from jaxkart.bench.timing import latency_stats, timed


def random_observation(rng, shape) -> dict:
    """An env observation: image uint8 `shape`, velocity [3], rotation [4]."""
    import numpy as np

    return {"image": rng.integers(0, 256, shape, dtype=np.uint8),
            "velocity": rng.normal(0, 10, 3).astype(np.float32),
            "rotation": rng.normal(0, 1, 4).astype(np.float32)}


def bench_policy_steps(pol, steps, reps, rng, shape) -> dict:
    """Acts through one episode; latencies of the `reps` acts starting at each listed step."""
    last = max(steps) + reps
    if last > pol.max_steps:
        raise ValueError(f"steps up to {last} exceed the policy's max_steps {pol.max_steps}")
    pol.act(random_observation(rng, shape))  # compile
    pol.reset()
    obs = [random_observation(rng, shape) for _ in range(16)]
    latencies = []
    for t in range(last):
        start = time.perf_counter()
        pol.act(obs[t % len(obs)])
        latencies.append(time.perf_counter() - start)
        pol.observe(1.0)
    return {str(s): latency_stats(latencies[s:s + reps]) for s in steps}


def bench_naive_steps(pol, steps, reps, rng, shape) -> dict:
    """The naive policy at each step: its history prefilled, then `reps` timed acts."""
    import numpy as np

    out = {}
    obs = random_observation(rng, shape)
    for s in steps:
        pol.reset()
        for _ in range(s):  # prefill the history without running the model
            pol.history["images"].append(obs["image"])
            pol.history["velocity"].append(obs["velocity"])
            pol.history["rotation"].append(obs["rotation"])
            pol.history["returns_to_go"].append(np.float32(pol.returns_to_go))
            pol.history["actions"].append(np.zeros(4, np.float32))
        pol.t = s
        latencies = []
        for i in range(reps + 1):
            start = time.perf_counter()
            pol.act(obs)
            if i:  # the first call compiles this length's bucket
                latencies.append(time.perf_counter() - start)
            pol.history = {k: v[:-1] for k, v in pol.history.items()}  # stay at step s
            pol.t = s
        out[str(s)] = latency_stats(latencies)
    return out


def policy_floors(config, variables, max_steps: int, reps: int, rng, shape) -> dict:
    """What a kv-cache action cannot avoid: encoding the new frame (the jitted embedding of
    one observation) and reading the whole cache once (a jitted sum over an f32 array of the
    cache's size: the memory floor at this machine's bandwidth)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxkart import models, policy

    dt = models.DecisionTransformer
    model = dt(config)
    obs = random_observation(rng, shape)
    frame = policy._frame_batch(config, jnp.asarray(obs["image"]), jnp.asarray(obs["velocity"]),
                                jnp.asarray(obs["rotation"]))
    embed = jax.jit(lambda v, f: model.apply(v, f, train=False, method=dt.embed_states))
    cache = models.init_cache(config, 1, max_steps)
    size = sum(int(x.size) for x in jax.tree_util.tree_leaves(cache))
    flat = jnp.asarray(np.random.default_rng(1).normal(size=size).astype(np.float32))
    read = jax.jit(jnp.sum)
    embed_s = timed(lambda: embed(variables, frame).block_until_ready(), 3, reps)
    read_s = timed(lambda: read(flat).block_until_ready(), 3, reps)
    return {"image_embedding_ms": 1e3 * statistics.median(embed_s),
            "cache_read_ms": 1e3 * statistics.median(read_s), "cache_mb": 4 * size / 1e6,
            "cache_read_gb_per_s": 4 * size / statistics.median(read_s) / 1e9}


def part_policy(s: Settings) -> dict:
    import jax
    import numpy as np

    from jaxkart import models, policy

    config = model_config(s.model, s.policy_max_steps, frozen=False).model
    variables = models.init_variables(config, jax.random.key(0))
    rng = np.random.default_rng(0)
    kwargs = dict(target_return=500.0, max_steps=s.policy_max_steps)
    steps, shape = list(s.policy_steps), tuple(config.image_shape)
    out = {"xla_flags": os.environ.get("XLA_FLAGS", ""), "max_steps": s.policy_max_steps}
    kv = policy.make_policy_fn(config, variables, **kwargs)
    out["kv_cache"] = bench_policy_steps(kv, steps, s.policy_reps, rng, shape)
    window_config = config.copy_and_resolve_references()
    window_config.context_length = s.window
    window = policy.make_policy_fn(window_config, variables, **kwargs)
    out["window"] = bench_policy_steps(window, steps, s.policy_reps, rng, shape)
    out["window"]["K"] = s.window
    naive_steps = [x for x in steps if x <= s.naive_max_step]
    naive = policy.NaivePolicy(config, variables, **kwargs)
    out["naive"] = bench_naive_steps(naive, naive_steps, s.naive_reps, rng, shape)
    out["floors"] = policy_floors(config, variables, s.policy_max_steps, s.policy_reps, rng,
                                  shape)
    return out
