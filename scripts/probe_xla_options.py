"""Do XLA CPU's library options change jaxkart's programs, and do they pay?

    python scripts/probe_xla_options.py              # every option, policy K=20 window and kv cache
    python scripts/probe_xla_options.py --steps 300 --reps 100

The options, set per compiled program (`Lowered.compile(compiler_options=...)`, the same
fields as XLA_FLAGS):
- default: this jaxlib's CPU backend (YNNPACK fusions for dots and convolutions);
- onednn / onednn_custom_call: `xla_cpu_use_onednn`, `xla_cpu_experimental_onednn_custom_call`;
- no_ynn: `xla_cpu_experimental_ynn_fusion_type=""` (no YNNPACK fusions: XLA's own emitters
  and Eigen).

1. For the encoder's training step (its gradient, batch 16) and one policy step: the fusion kinds
   and custom-call targets of the compiled program, and whether its text differs from the
   default's. An option that changes nothing here cannot change a timing.
2. Policy latency (single-threaded, as evaluate.py's workers run it): the same jitted policy step
   compiled under each option that changes it, run alternately call by call through one episode,
   so the machine's drift hits them alike; median ms over `reps` acts at each listed step, and the
   largest difference of the outputs from the default's.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
                           " intra_op_parallelism_threads=1").strip()  # the policy's runtime

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxkart import bench, models, policy  # noqa: E402

OPTIONS = {
    "default": {},
    "onednn": {"xla_cpu_use_onednn": True},
    "onednn_custom_call": {"xla_cpu_experimental_onednn_custom_call": True},
    "no_ynn": {"xla_cpu_experimental_ynn_fusion_type": ""},
}


def compile_with(lowered, options: dict):
    return lowered.compile(compiler_options=options) if options else lowered.compile()


def program_summary(text: str) -> str:
    kinds = collections.Counter(re.findall(r'"kind":"(__\w+)"', text))
    targets = collections.Counter(re.findall(r'custom_call_target="([^"]+)"', text))
    convs = len(re.findall(r"= \S+ convolution\(", text))
    parts = [f"{k} x{n}" for k, n in sorted(kinds.items())] + [
        f"custom-call {t} x{n}" for t, n in sorted(targets.items())] + [f"convolution x{convs}"]
    return ", ".join(parts)


def encoder_gradient(config):
    encoder = models.Encoder(config)
    images = jnp.zeros((16, *config.image_shape), jnp.uint8)
    variables = encoder.init(jax.random.key(0), images, train=False)

    def loss(params):
        out, _ = encoder.apply({"params": params, "batch_stats": variables["batch_stats"]},
                               images, train=True, mutable=["batch_stats"])
        return jnp.sum(out ** 2)

    return jax.jit(jax.grad(loss)).lower(variables["params"])


def policy_ab(config, variables, context: int | None, steps: list[int], reps: int, rng):
    """{option: {step: median ms}}, max |output - default output| per option."""
    c = config.copy_and_resolve_references()
    if context:
        c.context_length = context
    pol = policy.make_policy_fn(c, variables, target_return=500.0, max_steps=2000)
    observations = [bench._observation(rng, tuple(c.image_shape)) for _ in range(16)]

    def args(state, t):
        o = observations[t % len(observations)]
        return (variables, state, np.asarray(o["image"], np.uint8),
                np.asarray(o["velocity"], np.float32), np.asarray(o["rotation"], np.float32),
                np.float32(500.0 - t), np.int32(t))

    lowered = pol._step.lower(*args(pol._state, 0))
    texts, exes = {}, {}
    for name, options in OPTIONS.items():
        exe = compile_with(lowered, options)
        texts[name] = exe.as_text()
        if name == "default" or texts[name] != texts["default"]:  # the same program: not timed
            exes[name] = exe
    states = {n: policy.init_policy_state(c, max_steps=2000, window=pol.window) for n in exes}
    latencies = {n: [] for n in exes}
    diff = {n: 0.0 for n in exes}
    for t in range(max(steps) + reps):
        outs = {}
        for name, exe in exes.items():
            a = args(states[name], t)
            start = time.perf_counter()
            packed, states[name] = exe(*a)
            outs[name] = np.asarray(packed)
            latencies[name].append(time.perf_counter() - start)
        for name in exes:
            diff[name] = max(diff[name], float(np.max(np.abs(outs[name] - outs["default"]))))
    medians = {n: {s: 1e3 * statistics.median(lat[s:s + reps]) for s in steps}
               for n, lat in latencies.items()}
    return medians, diff, texts


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", default="10,1000", help="episode steps to time at")
    parser.add_argument("--reps", type=int, default=100, help="timed acts per step")
    args = parser.parse_args(argv)
    steps = [int(s) for s in args.steps.split(",")]
    config = bench.model_config("paper", 2000, frozen=False).model
    variables = models.init_variables(config, jax.random.key(0))
    print(f"jax {jax.__version__}, {os.cpu_count()} cores; policy single-threaded\n")

    lowered = encoder_gradient(config)
    default_text = compile_with(lowered, {}).as_text()
    print("| program | option | fusions / custom calls | differs from default |")
    print("|---|---|---|---|")
    for name, options in OPTIONS.items():
        text = compile_with(lowered, options).as_text()
        print(f"| encoder gradient | {name} | {program_summary(text)} | "
              f"{'yes' if text != default_text else 'no'} |")
    rng = np.random.default_rng(0)
    results = {}
    for context, label in ((20, "K=20 window"), (None, "kv cache")):
        results[label] = policy_ab(config, variables, context, steps, args.reps, rng)
        texts = results[label][2]
        for name in OPTIONS:
            print(f"| policy step, {label} | {name} | {program_summary(texts[name])} | "
                  f"{'yes' if texts[name] != texts['default'] else 'no'} |")
    print(f"\n| policy, median ms (alternating) | option | "
          + " | ".join(f"step {s}" for s in steps) + " | max output difference |")
    print("|---|---|" + "---|" * (len(steps) + 1))
    for label, (medians, diff, _) in results.items():
        for name in OPTIONS:
            if name not in medians:
                print(f"| {label} | {name} | " + " | ".join("= default" for _ in steps)
                      + " | the same program |")
                continue
            cells = " | ".join(f"{medians[name][s]:.3f}" for s in steps)
            print(f"| {label} | {name} | {cells} | {diff[name]:.2g} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
