"""Throughput benchmarks on the machine it runs on, in one run: a table and a JSON file.

    python -m jaxkart.bench                        # everything, paper-sized (~10 min on 2 cores)
    python -m jaxkart.bench --short                # every part at a tiny size (CI: ~2 min)
    python -m jaxkart.bench --parts train,torch    # only some parts
    python -m jaxkart.bench --out bench.json --batch 1 --time 600
    python -m jaxkart.bench --malloc tcmalloc      # every part's process preloads tcmalloc

Parts (each runs in its own fresh process, one after the other, so that they do not share
thread pools or caches):
  train   train-step throughput of jaxkart's jitted step (`training.train_step`), paper model,
          encoder trained end to end and frozen (cached embeddings): timesteps/s = batch * time /
          median step time over `--repeats` timed steps after compilation and 2 warmup steps.
  torch   the same model, batch and context in PyTorch (`jaxkart.bench_torch`: Hugging Face's
          DecisionTransformerModel and the reference CNN), timed the same way; then the ratio.
  flops   the FLOPs of the compiled end-to-end train step from XLA's cost analysis, the achieved
          FLOP/s, and this machine's f32 matrix-multiply peak (square jnp.dot) measured here.
  policy  latency per action (median, p99) at steps 10, 300, 1000 (and the last step) of an
          episode: the jitted kv-cache policy (whole-episode context), the K-window policy, and
          the reference's approach (`policy.NaivePolicy`: rerun the whole history every step).
  game    frames per second over whole laps: one rendered env, the parallel collector, no render.

Timings on a shared machine are noisy: compare numbers from the same run. `--short` checks only
that every part runs and that the JSON is complete (`check_complete`), not the numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxkart import fileio, malloc
from jaxkart.policy import with_policy_xla_flags

PARTS = ("train", "torch", "flops", "policy", "game")
# The policy part runs with POLICY_XLA_FLAGS, as evaluate.py's workers do (single-threaded).


# -- settings --------------------------------------------------------------------------------

def settings(short: bool, batch: int | None = None, time_steps: int | None = None,
             repeats: int | None = None) -> dict:
    """The sizes of one run: paper-sized, or tiny for --short."""
    if short:
        s = dict(model="tiny", batch=1, time=8, repeats=2, policy_steps=[2, 5, 9],
                 policy_reps=3, naive_reps=2, policy_max_steps=16, window=4, matmul_n=256,
                 game_max_steps=60, collector_workers=2)
    else:
        s = dict(model="paper", batch=1, time=600, repeats=5, policy_steps=[10, 300, 1000, 1950],
                 policy_reps=50, naive_reps=5, policy_max_steps=2000, window=20, matmul_n=2048,
                 game_max_steps=1500, collector_workers=2)
    for key, value in (("batch", batch), ("time", time_steps), ("repeats", repeats)):
        if value is not None:
            s[key] = int(value)
    return s


def model_config(size: str, time_steps: int, frozen: bool):
    """The experiment config (configs/full.py) at the paper's or the tiny size."""
    from configs import default, full

    config = full.get_config()
    if size == "tiny":
        default.tiny_model(config.model)
        config.model.image_shape = (96, 128, 3)
    config.model.frozen_encoder = frozen
    config.model.context_length = time_steps
    return config


def _median_timed(fn, warmup: int, repeats: int) -> list[float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


# -- train (jaxkart) -------------------------------------------------------------------------

def random_batch(config, batch: int, time_steps: int, seed: int = 0) -> dict:
    """A DT batch of random inputs, every step real (no padding)."""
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


def bench_jax_train(size: str, frozen: bool, batch: int, time_steps: int, repeats: int,
                    cost_analysis: bool = False, conv_impl: str | None = None) -> dict:
    """Median timed `training.train_step` of the experiment's model; optional XLA FLOPs."""
    import jax

    from jaxkart import training

    config = model_config(size, time_steps, frozen)
    if conv_impl is not None:
        config.model.conv_impl = conv_impl
    mesh, task, state, device_batch, compiled, compile_s = compiled_train_step(
        config, batch, time_steps)
    flops = None
    if cost_analysis:
        analysis = compiled.cost_analysis()
        analysis = analysis[0] if isinstance(analysis, list) else analysis
        flops = float(analysis["flops"])
    holder = {"state": state}

    def step():
        holder["state"], metrics = training.train_step(holder["state"], device_batch, task)
        jax.block_until_ready((holder["state"], metrics))
        holder["loss"] = float(metrics["loss"])

    times = _median_timed(step, 2, repeats)
    median = statistics.median(times)
    params = sum(x.size for x in jax.tree_util.tree_leaves(holder["state"].params))
    return {"framework": "jax", "jax_version": jax.__version__,
            "encoder": "frozen (cached embeddings)" if frozen else "trained end to end",
            "conv_impl": str(config.model.get("conv_impl", "xla")),
            "batch": batch, "time": time_steps, "devices": len(mesh.devices.flat),
            "compile_s": compile_s, "step_s_median": median, "step_s_all": times,
            "timesteps_per_s": batch * time_steps / median, "params": int(params),
            "loss": holder["loss"], "flops_per_step": flops}


def part_train(s: dict) -> dict:
    return {mode: bench_jax_train(s["model"], mode == "frozen", s["batch"], s["time"],
                                  s["repeats"])
            for mode in ("trained", "frozen")}


def part_torch(s: dict) -> dict:
    from jaxkart import bench_torch

    reason = bench_torch.available()
    if reason is not None:
        raise RuntimeError(f"{reason}: install the extra with `pip install -e .[torch]`")
    return {mode: bench_torch.bench_torch_train(
        frozen=(mode == "frozen"), batch=s["batch"], time=s["time"], repeats=s["repeats"],
        size=s["model"]) for mode in ("trained", "frozen")}


# -- flops -----------------------------------------------------------------------------------

def matmul_peak(n: int, repeats: int = 10) -> dict:
    """f32 [n, n] @ [n, n] with jnp.dot: the best and median FLOP/s (2 n^3 per product)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    dot = jax.jit(jnp.dot)
    times = _median_timed(lambda: dot(a, b).block_until_ready(), 2, repeats)
    flops = 2.0 * n ** 3
    return {"n": n, "flops_per_product": flops, "seconds_all": times,
            "peak_flops_per_s": flops / min(times),
            "median_flops_per_s": flops / statistics.median(times)}


def part_flops(s: dict) -> dict:
    peak = matmul_peak(s["matmul_n"])
    step = bench_jax_train(s["model"], False, s["batch"], s["time"], s["repeats"],
                           cost_analysis=True)
    achieved = step["flops_per_step"] / step["step_s_median"]
    return {"train_step_flops": step["flops_per_step"], "train_step_s_median":
            step["step_s_median"], "achieved_flops_per_s": achieved,
            "matmul": peak, "fraction_of_matmul_peak": achieved / peak["peak_flops_per_s"]}


# -- policy ----------------------------------------------------------------------------------

def _observation(rng, shape):
    import numpy as np

    return {"image": rng.integers(0, 256, shape, dtype=np.uint8),
            "velocity": rng.normal(0, 10, 3).astype(np.float32),
            "rotation": rng.normal(0, 1, 4).astype(np.float32)}


def _latency_stats(latencies) -> dict:
    import numpy as np

    ms = 1e3 * np.asarray(latencies)
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "n": int(len(ms))}


def bench_policy_steps(pol, steps, reps, rng, shape) -> dict:
    """Acts through one episode; latencies of the `reps` acts starting at each listed step."""
    last = max(steps) + reps
    if last > pol.max_steps:
        raise ValueError(f"steps up to {last} exceed the policy's max_steps {pol.max_steps}")
    pol.act(_observation(rng, shape))  # compile
    pol.reset()
    obs = [_observation(rng, shape) for _ in range(16)]
    latencies = []
    for t in range(last):
        start = time.perf_counter()
        pol.act(obs[t % len(obs)])
        latencies.append(time.perf_counter() - start)
        pol.observe(1.0)
    return {str(s): _latency_stats(latencies[s:s + reps]) for s in steps}


def bench_naive_steps(pol, steps, reps, rng, shape) -> dict:
    """The naive policy at each step: its history prefilled, then `reps` timed acts."""
    import numpy as np

    out = {}
    obs = _observation(rng, shape)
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
        out[str(s)] = _latency_stats(latencies)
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
    obs = _observation(rng, shape)
    frame = policy._frame_batch(config, jnp.asarray(obs["image"]), jnp.asarray(obs["velocity"]),
                                jnp.asarray(obs["rotation"]))
    embed = jax.jit(lambda v, f: model.apply(v, f, train=False, method=dt.embed_states))
    cache = models.init_cache(config, 1, max_steps)
    size = sum(int(x.size) for x in jax.tree_util.tree_leaves(cache))
    flat = jnp.asarray(np.random.default_rng(1).normal(size=size).astype(np.float32))
    read = jax.jit(jnp.sum)
    embed_s = _median_timed(lambda: embed(variables, frame).block_until_ready(), 3, reps)
    read_s = _median_timed(lambda: read(flat).block_until_ready(), 3, reps)
    return {"image_embedding_ms": 1e3 * statistics.median(embed_s),
            "cache_read_ms": 1e3 * statistics.median(read_s), "cache_mb": 4 * size / 1e6,
            "cache_read_gb_per_s": 4 * size / statistics.median(read_s) / 1e9}


def part_policy(s: dict) -> dict:
    import jax

    from jaxkart import models, policy

    config = model_config(s["model"], s["policy_max_steps"], frozen=False).model
    variables = models.init_variables(config, jax.random.key(0))
    import numpy as np

    rng = np.random.default_rng(0)
    kwargs = dict(target_return=500.0, max_steps=s["policy_max_steps"])
    steps, shape = s["policy_steps"], tuple(config.image_shape)
    out = {"xla_flags": os.environ.get("XLA_FLAGS", ""), "max_steps": s["policy_max_steps"]}
    kv = policy.make_policy_fn(config, variables, **kwargs)
    out["kv_cache"] = bench_policy_steps(kv, steps, s["policy_reps"], rng, shape)
    window_config = config.copy_and_resolve_references()
    window_config.context_length = s["window"]
    window = policy.make_policy_fn(window_config, variables, **kwargs)
    out["window"] = bench_policy_steps(window, steps, s["policy_reps"], rng, shape)
    out["window"]["K"] = s["window"]
    naive_steps = [x for x in steps if x <= 1000]
    naive = policy.NaivePolicy(config, variables, **kwargs)
    out["naive"] = bench_naive_steps(naive, naive_steps, s["naive_reps"], rng, shape)
    out["floors"] = policy_floors(config, variables, s["policy_max_steps"], s["policy_reps"],
                                  rng, shape)
    return out


# -- game ------------------------------------------------------------------------------------

def part_game(s: dict) -> dict:
    from jaxkart import bench_game

    return bench_game.speed(workers=s["collector_workers"], max_steps=s["game_max_steps"])


# -- running parts in fresh processes ---------------------------------------------------------

PART_FUNCTIONS = {"train": part_train, "torch": part_torch, "flops": part_flops,
                  "policy": part_policy, "game": part_game}


def run_part(name: str, s: dict) -> dict:
    """Runs one part in a fresh Python process; returns its result (or raises)."""
    env = malloc.child_env(os.environ, s.get("malloc", "system"))
    if name == "policy":
        env["XLA_FLAGS"] = with_policy_xla_flags(env.get("XLA_FLAGS"))
    root = Path(__file__).resolve().parent.parent
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "part.json"
        cmd = [sys.executable, "-m", "jaxkart.bench", "--_part", name, "--_settings",
               json.dumps(s), "--_part_out", str(out)]
        start = time.perf_counter()
        proc = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True,
                              check=False)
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


def derive(result: dict) -> dict:
    """Ratios of the parts that ran."""
    out = {}
    train, torch_ = result.get("train"), result.get("torch")
    if train and torch_:
        out["jax_over_torch"] = {mode: train[mode]["timesteps_per_s"] /
                                 torch_[mode]["timesteps_per_s"] for mode in ("trained", "frozen")}
    return out


# The fields a complete result has (checked by --short in CI); "a.b" are nested keys.
REQUIRED = {
    "train": ["trained.timesteps_per_s", "frozen.timesteps_per_s", "trained.step_s_median",
              "frozen.step_s_median", "trained.params"],
    "torch": ["trained.timesteps_per_s", "frozen.timesteps_per_s", "trained.params"],
    "flops": ["train_step_flops", "achieved_flops_per_s", "matmul.peak_flops_per_s",
              "fraction_of_matmul_peak"],
    "policy": ["kv_cache", "window", "naive", "floors.image_embedding_ms",
               "floors.cache_read_ms"],
    "game": ["rendered_one_env_fps", "collector_fps_total", "no_render_steps_per_s"],
}


def _lookup(tree: dict, dotted: str):
    for key in dotted.split("."):
        tree = tree[key]
    return tree


def check_complete(result: dict, parts=PARTS) -> list[str]:
    """The problems of a result (missing parts or fields, non-positive or non-finite numbers)."""
    problems = []
    for part in parts:
        if part not in result:
            problems.append(f"part {part} is missing")
            continue
        for field in REQUIRED[part]:
            try:
                value = _lookup(result[part], field)
            except (KeyError, TypeError):
                problems.append(f"{part}.{field} is missing")
                continue
            if isinstance(value, dict):  # policy modes: every step has positive latencies
                steps = {k: v for k, v in value.items() if isinstance(v, dict)}
                if not steps:
                    problems.append(f"{part}.{field} has no steps")
                for step, stats in steps.items():
                    if not (stats.get("median_ms", 0) > 0 and stats.get("p99_ms", 0) > 0):
                        problems.append(f"{part}.{field}.{step} has no latencies")
            elif not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                problems.append(f"{part}.{field} = {value!r} is not a positive number")
    if "train" in parts and "torch" in parts and "jax_over_torch" not in result.get("derived",
                                                                                     {}):
        problems.append("derived.jax_over_torch is missing")
    return problems


# -- the table -------------------------------------------------------------------------------

def format_table(result: dict) -> str:
    """Markdown tables of a result (the parts that ran)."""
    s, lines = result["settings"], []
    m = result["machine"]
    lines.append(f"Machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']}"
                 f"{', torch ' + m['torch'] if m.get('torch') else ''}; "
                 f"load average at start {m['load_average_1m_start']:.1f}.")
    lines.append(f"Model: {s['model']}-sized; train step batch {s['batch']} x {s['time']} steps "
                 f"(whole-episode context), median of {s['repeats']} timed steps; memory "
                 f"allocator of every part: {s.get('malloc', 'system')}.")
    lines.append("")
    train, torch_ = result.get("train"), result.get("torch")
    if train or torch_:
        lines += ["| train step | jaxkart timesteps/s | PyTorch timesteps/s | jaxkart / PyTorch |",
                  "|---|---|---|---|"]
        for mode, label in (("trained", "encoder trained end to end"),
                            ("frozen", "encoder frozen (cached embeddings)")):
            j = train[mode]["timesteps_per_s"] if train else float("nan")
            t = torch_[mode]["timesteps_per_s"] if torch_ else float("nan")
            lines.append(f"| {label} | {j:.0f} | {t:.0f} | {j / t:.2f}x |")
        lines.append("")
    flops = result.get("flops")
    if flops:
        lines += ["| FLOP/s of the end-to-end train step | value |", "|---|---|",
                  f"| XLA cost analysis, FLOPs per step | {flops['train_step_flops'] / 1e9:.2f} G |",
                  f"| achieved | {flops['achieved_flops_per_s'] / 1e9:.1f} GFLOP/s |",
                  f"| f32 matmul peak ({flops['matmul']['n']}^2, jnp.dot) | "
                  f"{flops['matmul']['peak_flops_per_s'] / 1e9:.1f} GFLOP/s |",
                  f"| fraction of the peak | {100 * flops['fraction_of_matmul_peak']:.1f}% |", ""]
    pol = result.get("policy")
    if pol:
        steps = [k for k in pol["kv_cache"] if isinstance(pol["kv_cache"][k], dict)]
        lines += ["| policy latency per action, median / p99 ms | " + " | ".join(
            f"step {k}" for k in steps) + " |", "|---" * (len(steps) + 1) + "|"]
        for mode, label in (("kv_cache", "kv cache (whole episode)"),
                            ("window", f"K={pol['window'].get('K')} window"),
                            ("naive", "reference: rerun the history")):
            cells = [f"{pol[mode][k]['median_ms']:.2f} / {pol[mode][k]['p99_ms']:.2f}"
                     if k in pol[mode] else "-" for k in steps]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        floors = pol.get("floors")
        if floors:
            lines += ["", f"Per kv-cache action, unavoidable: encoding the frame "
                      f"{floors['image_embedding_ms']:.2f} ms; reading the "
                      f"{floors['cache_mb']:.1f} MB cache once {floors['cache_read_ms']:.2f} ms "
                      f"({floors['cache_read_gb_per_s']:.1f} GB/s, one thread)."]
        lines.append("")
    game = result.get("game")
    if game:
        lines += ["| game over whole laps | frames/s |", "|---|---|",
                  f"| one rendered env | {game['rendered_one_env_fps']:.0f} |",
                  f"| collector, {game['collector_workers']} workers, total | "
                  f"{game['collector_fps_total']:.0f} |",
                  f"| no rendering | {game['no_render_steps_per_s']:.0f} |", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", action="store_true", help="tiny sizes, completeness only")
    parser.add_argument("--parts", default=",".join(PARTS), help=f"subset of {','.join(PARTS)}")
    parser.add_argument("--out", default="bench.json", help="JSON result file (written "
                        "atomically; an existing one is kept as <out>.previous)")
    parser.add_argument("--batch", type=int, help="train step: episodes per batch")
    parser.add_argument("--time", type=int, help="train step: steps per episode (context)")
    parser.add_argument("--repeats", type=int, help="train step: timed steps")
    parser.add_argument("--malloc", default="system",
                        help=f"{' or '.join(malloc.ALLOCATORS)}: the memory allocator of every "
                        "part's process (tcmalloc: preloaded; the same for jaxkart and PyTorch)")
    parser.add_argument("--_part", help=argparse.SUPPRESS)
    parser.add_argument("--_settings", help=argparse.SUPPRESS)
    parser.add_argument("--_part_out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args._part:  # a child process: run one part, write its JSON
        result = PART_FUNCTIONS[args._part](json.loads(args._settings))
        result["malloc"] = malloc.loaded()
        Path(args._part_out).write_text(json.dumps(result))
        return 0

    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        print(f"error: unknown part(s) {unknown}; choose from {','.join(PARTS)}", file=sys.stderr)
        return 2
    for name, value in (("batch", args.batch), ("time", args.time), ("repeats", args.repeats)):
        if value is not None and value < 1:
            print(f"error: --{name} must be >= 1, not {value}", file=sys.stderr)
            return 2
    out = Path(args.out)
    if out.exists() and out.is_dir():
        print(f"error: --out {out} is a directory; give a file name", file=sys.stderr)
        return 2
    s = settings(args.short, args.batch, args.time, args.repeats)
    s["malloc"] = args.malloc
    try:  # the parts' environment is built the same way (run_part)
        malloc.check(args.malloc, "--malloc")
        malloc.child_env(os.environ, args.malloc)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result = {"command": " ".join(["python -m jaxkart.bench", *(argv or sys.argv[1:])]),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "short": args.short,
              "settings": s, "machine": machine_info()}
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


if __name__ == "__main__":
    sys.exit(main())
