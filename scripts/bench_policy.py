"""Per-step latency of the policy for the paper-sized model: kv cache, K window, and naive.

    .venv/bin/python scripts/bench_policy.py                 # all three, steps 10/300/1000
    .venv/bin/python scripts/bench_policy.py --modes kv --steps 10,300,1000 --reps 50

Latencies are host wall-clock per `act` (one jitted call plus the transfers), measured over
`reps` consecutive steps starting at each listed step; the weights are random (latency does not
depend on their values). The naive policy (the reference's approach: rerun the whole history,
re-encoding every image) is timed at each step after prefilling its history.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from jaxkart import models, policy


def observation(rng, shape):
    return {"image": rng.integers(0, 256, shape, dtype=np.uint8),
            "velocity": rng.normal(0, 10, 3).astype(np.float32),
            "rotation": rng.normal(0, 1, 4).astype(np.float32)}


def summarize(latencies):
    ms = 1e3 * np.asarray(latencies)
    return f"median {np.median(ms):8.2f} ms  p99 {np.percentile(ms, 99):8.2f} ms  (n={len(ms)})"


def bench_policy(pol, steps, reps, rng, shape):
    """Acts until max(steps) + reps; returns {step: latencies of steps [step, step + reps)}."""
    last = max(steps) + reps
    pol.act(observation(rng, shape))  # compile
    pol.reset()
    latencies = []
    obs = [observation(rng, shape) for _ in range(16)]
    for t in range(last):
        start = time.perf_counter()
        pol.act(obs[t % len(obs)])
        latencies.append(time.perf_counter() - start)
        pol.observe(1.0)
    return {s: latencies[s:s + reps] for s in steps}


def bench_naive(pol, steps, reps, rng, shape):
    out = {}
    obs = observation(rng, shape)
    for s in steps:
        pol.reset()
        for _ in range(s):  # prefill the history without running the model
            pol.history["images"].append(obs["image"])
            pol.history["velocity"].append(obs["velocity"])
            pol.history["rotation"].append(obs["rotation"])
            pol.history["returns_to_go"].append(np.float32(pol.returns_to_go))
            pol.history["actions"].append(np.zeros(4, np.float32))
        pol.t = s
        pol.act(obs)  # compile this length's bucket
        latencies = []
        for _ in range(reps):
            start = time.perf_counter()
            pol.act(obs)
            latencies.append(time.perf_counter() - start)
        out[s] = latencies
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", default="kv,window,naive")
    parser.add_argument("--steps", default="10,300,1000")
    parser.add_argument("--reps", type=int, default=50)
    parser.add_argument("--naive-reps", type=int, default=5)
    parser.add_argument("--window", type=int, default=20, help="K of the window mode")
    parser.add_argument("--max-steps", type=int, default=2000)
    args = parser.parse_args()
    steps = [int(s) for s in args.steps.split(",")]
    cfg = models.default_model_config()
    cfg.context_length = args.max_steps
    variables = models.init_variables(cfg, jax.random.key(0))
    rng = np.random.default_rng(0)
    print(f"device {jax.devices()[0]}  cpus {os.cpu_count()}  load {os.getloadavg()[0]:.1f}  "
          f"paper-sized model, max_steps {args.max_steps}")
    for mode in args.modes.split(","):
        mode_cfg = cfg.copy_and_resolve_references()
        if mode == "window":
            mode_cfg.context_length = args.window
        kwargs = dict(target_return=500.0, max_steps=args.max_steps)
        if mode == "naive":
            results = bench_naive(policy.NaivePolicy(cfg, variables, **kwargs), steps,
                                  args.naive_reps, rng, cfg.image_shape)
            label = "naive (rerun history)"
        else:
            pol = policy.make_policy_fn(mode_cfg, variables, **kwargs)
            results = bench_policy(pol, steps, args.reps, rng, cfg.image_shape)
            label = pol.mode + (f" K={args.window}" if mode == "window" else "")
            assert pol.num_traces == 1
        for s, latencies in results.items():
            print(f"{label:24s} step {s:5d}: {summarize(latencies)}")


if __name__ == "__main__":
    main()
