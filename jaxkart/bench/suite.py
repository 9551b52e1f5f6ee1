"""Throughput benchmarks on the machine it runs on, in one run: a table and a JSON file.

    python -m jaxkart.bench                        # everything, paper-sized (~10 min on 2 cores)
    python -m jaxkart.bench --short                # every part at a tiny size (CI: ~2 min)
    python -m jaxkart.bench --parts train,torch    # only some parts
    python -m jaxkart.bench --out bench.json --batch 1 --time 600
    python -m jaxkart.bench --malloc tcmalloc      # every part's process preloads tcmalloc
    python -m jaxkart.bench --parts train --modes frozen --attention-block 0,300
    python -m jaxkart.bench --parts train --modes trained --conv-impl xla,fast
    python -m jaxkart.bench --help                 # every size, with its paper and short values

Parts (each runs in its own fresh process, one after the other, so that they do not share
thread pools or caches):
  train   train-step throughput of jaxkart's jitted step (`training.train_step`), paper model,
          encoder trained end to end and frozen (cached embeddings): timesteps/s = batch * time /
          median step time over `--repeats` timed steps after compilation and `--warmup` steps
          (jaxkart.bench.train); `--conv-impl`, `--attention-block`: variants compared with their
          timed steps alternating.
  torch   the same model, batch and context in PyTorch (jaxkart.bench.torch_reference: Hugging
          Face's DecisionTransformerModel and the reference CNN), timed the same way; then the
          ratio.
  flops   the FLOPs of the compiled end-to-end train step from XLA's cost analysis, the achieved
          FLOP/s, and this machine's f32 matrix-multiply peak (square jnp.dot) measured here.
  policy  latency per action (median, p99) at steps 10, 300, 1000 and 1950 of an episode: the
          jitted kv-cache policy (whole-episode context), the K-window policy, and the
          reference's approach (`policy.NaivePolicy`: rerun the whole history every step).
  game    frames per second over whole laps: one rendered env, the parallel collector, no render
          (jaxkart.bench.game).

Timings on a shared machine are noisy: compare numbers from the same run. `--short` checks only
that every part runs and that the JSON is complete (`check_complete`), not the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jaxkart
from jaxkart import determinism, fileio, malloc
from jaxkart.bench import settings
from jaxkart.bench.report import PARTS, check_complete, derive, format_table

# Each part's function (module:function of jaxkart.bench), imported in the part's process only.
PART_FUNCTIONS = {"train": "train:part_train", "torch": "torch_reference:part_torch",
                  "flops": "flops:part_flops", "policy": "policy_latency:part_policy",
                  "game": "game:part_game"}


def run_part_here(name: str, s: settings.Settings) -> dict:
    """Runs one part in this process."""
    module, function = PART_FUNCTIONS[name].split(":")
    return getattr(importlib.import_module(f"jaxkart.bench.{module}"), function)(s)


def run_part(name: str, s: settings.Settings) -> dict:
    """Runs one part in a fresh Python process; returns its result (or raises)."""
    env = malloc.child_env(os.environ, s.malloc)
    if name == "policy":  # as evaluate.py's workers run the policy: single-threaded
        env["XLA_FLAGS"] = determinism.with_policy_xla_flags(env.get("XLA_FLAGS"))
    # The part imports the jaxkart this process imported (a checkout or an installed package).
    package_parent = Path(jaxkart.__file__).resolve().parents[1]
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(package_parent),
                                                      env.get("PYTHONPATH")]))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "part.json"
        cmd = [sys.executable, "-m", "jaxkart.bench", "--_part", name, "--_settings",
               json.dumps(dataclasses.asdict(s)), "--_part_out", str(out)]
        start = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - start
        if proc.returncode != 0 or not out.exists():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            raise RuntimeError(f"part {name} failed (exit {proc.returncode}): {tail[0]}")
        result = json.loads(out.read_text())
    result["wall_s"] = wall
    return result


def machine_info() -> dict:
    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import jax

    info = {"cpu": model, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__,
            "jax_backend": jax.default_backend(), "load_average_1m_start": os.getloadavg()[0]}
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        info["torch"] = None
    return info


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jaxkart.bench",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--short", action="store_true",
                        help="every size tiny (the values after --short: below), completeness "
                        "only")
    parser.add_argument("--parts", default=",".join(PARTS), help=f"subset of {','.join(PARTS)}")
    parser.add_argument("--out", default="bench.json", help="JSON result file (written "
                        "atomically; an existing one is kept as <out>.previous)")
    settings.add_arguments(parser)
    parser.add_argument("--_part", help=argparse.SUPPRESS)
    parser.add_argument("--_settings", help=argparse.SUPPRESS)
    parser.add_argument("--_part_out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args._part:  # a child process: run one part, write its JSON
        s = settings.Settings.from_dict(json.loads(args._settings))
        result = run_part_here(args._part, s)
        result["malloc"] = malloc.loaded()
        Path(args._part_out).write_text(json.dumps(result))
        return 0

    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        print(f"error: unknown part(s) {unknown}; choose from {','.join(PARTS)}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and out.is_dir():
        print(f"error: --out {out} is a directory; give a file name", file=sys.stderr)
        return 2
    try:  # the parts' environment is built the same way (run_part)
        s = settings.from_arguments(args)
        malloc.check(s.malloc, "--malloc")
        malloc.child_env(os.environ, s.malloc)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result = {"command": " ".join(["python -m jaxkart.bench", *(argv or sys.argv[1:])]),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "short": args.short,
              "settings": dataclasses.asdict(s), "machine": machine_info()}
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        def tqdm(x, **_):
            return x
    failed = []
    for name in tqdm(parts, desc="bench", unit="part"):
        try:
            result[name] = run_part(name, s)
        except RuntimeError as e:
            failed.append(str(e))
            print(f"error: {e}", file=sys.stderr)
    result["derived"] = derive(result)
    result["machine"]["load_average_1m_end"] = os.getloadavg()[0]
    if out.exists():  # an earlier result is kept beside the new one, not overwritten
        os.replace(out, out.with_name(out.name + ".previous"))
    fileio.write_json(out, result)
    print(format_table(result))
    print(f"wrote {out}")
    problems = check_complete(result, parts)
    if problems or failed:
        print(f"error: incomplete result: {'; '.join(problems[:5])}", file=sys.stderr)
        return 1
    return 0
