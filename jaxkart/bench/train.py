"""The train part: throughput of jaxkart's jitted `training.train_step` on the experiment's model,
the image encoder trained end to end and frozen (cached embeddings).

One batch of `batch` random episodes of `time` steps (all real, no padding), on all local
devices; timesteps/s = batch * time / the median of `repeats` timed steps after compilation and
`warmup` untimed steps. Variants of the model (several `conv_impl`s or `attention_block`s) each
get their own compiled step, and their timed steps alternate, so that a busy machine slows them
alike.
"""

from __future__ import annotations

import statistics
import time

from jaxkart.bench.settings import Settings, model_config


def random_batch(config, batch: int, time_steps: int, seed: int = 0) -> dict:
    """A DT batch of random inputs [batch, time_steps, ...], every step real (no padding)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    b, t = batch, time_steps
    out = {
        "velocity": rng.normal(0, 10, (b, t, 3)).astype(np.float32),
        "rotation": rng.normal(0, 1, (b, t, 4)).astype(np.float32),
        "actions": rng.uniform(0, 1, (b, t, 4)).astype(np.float32),
        "returns_to_go": np.linspace(300, 0, t, dtype=np.float32)[None].repeat(b, 0),
        "timesteps": np.arange(t, dtype=np.int32)[None].repeat(b, 0),
        "mask": np.ones((b, t), bool),
    }
    if config.model.frozen_encoder:
        out["image_embeddings"] = rng.normal(
            size=(b, t, config.model.image_embed_dim)).astype(np.float32)
    else:
        out["images"] = rng.integers(0, 256, (b, t, *config.model.image_shape), dtype=np.uint8)
    return out


def compiled_train_step(config, batch: int, time_steps: int):
    """(mesh, task, state, device batch, compiled step, compile seconds) of `config` on a
    random [batch, time_steps] batch, on all local devices."""
    import jax

    from jaxkart import training

    config.data.batch_size = batch
    mesh = training.make_mesh(0)
    task = training.make_task(config, mesh)
    state, _ = training.create_train_state(config, task)
    state = jax.device_put(state, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    device_batch = training.batch_putter(mesh)(random_batch(config, batch, time_steps))
    start = time.perf_counter()
    compiled = training.train_step.lower(state, device_batch, task).compile()
    return mesh, task, state, device_batch, compiled, time.perf_counter() - start


def _train_setup(size: str, frozen: bool, batch: int, time_steps: int, overrides: dict,
                 cost_analysis: bool):
    """(step function -> seconds, its holder of state and loss, the result's static fields)."""
    import jax

    from jaxkart import training

    config = model_config(size, time_steps, frozen, **overrides)
    mesh, task, state, device_batch, compiled, compile_s = compiled_train_step(
        config, batch, time_steps)
    flops = None
    if cost_analysis:
        analysis = compiled.cost_analysis()
        analysis = analysis[0] if isinstance(analysis, list) else analysis
        flops = float(analysis["flops"])
    holder = {"state": state}

    def step() -> float:
        start = time.perf_counter()
        holder["state"], metrics = training.train_step(holder["state"], device_batch, task)
        jax.block_until_ready((holder["state"], metrics))
        elapsed = time.perf_counter() - start
        holder["loss"] = float(metrics["loss"])
        return elapsed

    params = sum(x.size for x in jax.tree_util.tree_leaves(state.params))
    info = {"framework": "jax", "jax_version": jax.__version__,
            "encoder": "frozen (cached embeddings)" if frozen else "trained end to end",
            "conv_impl": str(config.model.conv_impl),
            "attention_block": int(config.model.attention_block),
            "batch": batch, "time": time_steps, "devices": len(mesh.devices.flat),
            "device": str(jax.devices()[0].device_kind), "compile_s": compile_s,
            "params": int(params), "flops_per_step": flops}
    return step, holder, info


def bench_jax_train(size: str, frozen: bool, batch: int, time_steps: int, repeats: int,
                    warmup: int = 2, variants: tuple[dict, ...] = ({},),
                    cost_analysis: bool = False) -> list[dict]:
    """One result per variant (model config overrides) of the timed `training.train_step`;
    with several, their timed steps alternate. cost_analysis: XLA's FLOPs per step too."""
    setups = [_train_setup(size, frozen, batch, time_steps, v, cost_analysis) for v in variants]
    times = [[] for _ in setups]
    for i in range(warmup + repeats):
        for k, (step, _, _) in enumerate(setups):
            elapsed = step()
            if i >= warmup:
                times[k].append(elapsed)
    results = []
    for (_, holder, info), ts in zip(setups, times, strict=True):
        median = statistics.median(ts)
        results.append({**info, "step_s_median": median, "step_s_all": ts,
                        "timesteps_per_s": batch * time_steps / median,
                        "loss": holder["loss"]})
    return results


def variants(s: Settings, mode: str) -> tuple[dict, ...]:
    """The model overrides compared in `mode`; ({},): the config's own. The frozen step has no
    convolution, so conv_impl variants are left out of it."""
    conv = [] if mode == "frozen" else [{"conv_impl": c} for c in s.conv_impl]
    return tuple(conv + [{"attention_block": b} for b in s.attention_block]) or ({},)


def part_train(s: Settings) -> dict:
    """{mode: the first variant's result} for each mode, and {"variants": {mode: [every
    variant's result]}} when several are compared."""
    out, compared = {}, {}
    for mode in s.modes:
        results = bench_jax_train(s.model, mode == "frozen", s.batch, s.time, s.repeats,
                                  s.warmup, variants(s, mode))
        out[mode] = results[0]
        if len(results) > 1:
            compared[mode] = results
    if compared:
        out["variants"] = compared
    return out
