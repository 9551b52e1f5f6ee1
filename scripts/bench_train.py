"""Train-step throughput of the paper's model (configs/full.py sizes), encoder trained and frozen.

    python scripts/bench_train.py                       # batch 1 x 600 steps, both modes
    python scripts/bench_train.py --time 1024 --repeats 5 --modes frozen
    python scripts/bench_train.py --modes trained --conv-impl xla,fast   # compare convolutions
    python scripts/bench_train.py --modes frozen --attention-block 0,300  # compare attentions

Whole-episode context: one batch of `batch` random episodes of `time` steps (all real, no
padding), fed to the real jitted `training.train_step` on all local devices. Prints, per mode,
the compile time and the median over `repeats` timed steps (after 2 warmup steps) as steps/s and
timesteps/s (batch * time / step time), and one JSON line per mode at the end. With several
`--conv-impl`s or `--attention-block`s, each variant gets its own compiled step and the timed
steps alternate between them, so that a busy machine slows them alike.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

from configs import full  # noqa: E402
from jaxkart import training  # noqa: E402
from jaxkart.bench import compiled_train_step  # noqa: E402


def _setup(frozen: bool, batch: int, time_steps: int, overrides: dict):
    """(step function, compile seconds, device count, device kind) for one configuration."""
    config = full.get_config()
    config.model.frozen_encoder = frozen
    config.model.context_length = time_steps
    config.model.update(overrides)
    mesh, task, state, device_batch, _, compile_s = compiled_train_step(config, batch, time_steps)
    holder = {"state": state}

    def step() -> tuple[float, dict]:
        start = time.perf_counter()
        holder["state"], metrics = training.train_step(holder["state"], device_batch, task)
        jax.block_until_ready((holder["state"], metrics))
        return time.perf_counter() - start, metrics

    return step, compile_s, len(mesh.devices.flat), str(jax.devices()[0].device_kind)


def bench(frozen: bool, batch: int, time_steps: int, repeats: int,
          variants: tuple[dict, ...] = ({},)) -> list[dict]:
    """One result per variant (model config overrides); with several, their timed steps
    alternate."""
    setups = [_setup(frozen, batch, time_steps, v) for v in variants]
    times = [[] for _ in setups]
    metrics = [None] * len(setups)
    for i in range(2 + repeats):
        for k, (step, *_) in enumerate(setups):
            elapsed, metrics[k] = step()
            if i >= 2:
                times[k].append(elapsed)
    results = []
    defaults = full.get_config().model
    for variant, (_, compile_s, devices, device), ts, m in zip(variants, setups, times, metrics,
                                                               strict=True):
        median = statistics.median(ts)
        results.append({
            "encoder": "frozen (cached embeddings)" if frozen else "trained end to end",
            "conv_impl": variant.get("conv_impl", defaults.conv_impl),
            "attention_block": variant.get("attention_block", defaults.attention_block),
            "batch": batch, "time": time_steps, "devices": devices, "device": device,
            "compile_s": round(compile_s, 2), "step_s_median": round(median, 4),
            "step_s_all": [round(t, 4) for t in ts], "steps_per_s": round(1 / median, 3),
            "timesteps_per_s": round(batch * time_steps / median, 1),
            "loss": float(m["loss"])})
    return results


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1, help="episodes per step")
    parser.add_argument("--time", type=int, default=600, help="steps per episode (context)")
    parser.add_argument("--repeats", type=int, default=5, help="timed steps per mode")
    parser.add_argument("--modes", default="trained,frozen", help="trained, frozen or both")
    parser.add_argument("--conv-impl", default="",
                        help="model.conv_impl, or a comma list (e.g. xla,fast) to compare: their "
                             "timed steps alternate; default: the config's")
    parser.add_argument("--attention-block", default="",
                        help="model.attention_block (0: plain attention), or a comma list "
                             "(e.g. 0,300) to compare; default: the config's")
    args = parser.parse_args()
    try:
        blocks = [int(b) for b in args.attention_block.split(",")] if args.attention_block else []
    except ValueError:
        parser.error(f"--attention-block takes integers, got {args.attention_block!r}")
    impls = args.conv_impl.split(",") if args.conv_impl else []
    variants = ([{"conv_impl": i} for i in impls] + [{"attention_block": b} for b in blocks]
                or [{}])
    results = []
    for mode in args.modes.split(","):
        chosen = variants
        if mode == "frozen":  # no convolution in the frozen train step: drop conv variants
            chosen = [v for v in variants if "conv_impl" not in v] or [{}]
        for result in bench(mode == "frozen", args.batch, args.time, args.repeats,
                            tuple(chosen)):
            print(f"{result['encoder']:>28} [conv {result['conv_impl']}, attention block "
                  f"{result['attention_block']}]: "
                  f"{result['timesteps_per_s']:>9.1f} timesteps/s "
                  f"({result['step_s_median'] * 1e3:.1f} ms/step median of {args.repeats}, "
                  f"compile {result['compile_s']:.1f} s, {result['devices']} x "
                  f"{result['device']})", flush=True)
            results.append(result)
    for result in results:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
