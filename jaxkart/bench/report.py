"""A benchmark result: its derived ratios, its completeness check, and its Markdown tables."""

from __future__ import annotations

import math

from jaxkart.bench.settings import MODES

PARTS = ("train", "torch", "flops", "policy", "game")
MODE_LABELS = {"trained": "encoder trained end to end",
               "frozen": "encoder frozen (cached embeddings)"}
# The fields a complete result has (checked by --short in CI); "a.b" are nested keys. The train
# and torch parts have them per mode (result["settings"]["modes"]).
PER_MODE = {"train": ["timesteps_per_s", "step_s_median", "params"],
            "torch": ["timesteps_per_s", "params"]}
REQUIRED = {
    "flops": ["train_step_flops", "achieved_flops_per_s", "matmul.peak_flops_per_s",
              "fraction_of_matmul_peak"],
    "policy": ["kv_cache", "window", "naive", "floors.image_embedding_ms",
               "floors.cache_read_ms"],
    "game": ["rendered_one_env_fps", "collector_fps_total", "no_render_steps_per_s"],
}


def _modes(result: dict) -> tuple[str, ...]:
    return tuple(result.get("settings", {}).get("modes", MODES))


def derive(result: dict) -> dict:
    """Ratios of the parts that ran: jaxkart's timesteps/s over PyTorch's, per mode."""
    out = {}
    train, torch_ = result.get("train"), result.get("torch")
    if train and torch_:
        out["jax_over_torch"] = {mode: train[mode]["timesteps_per_s"] /
                                 torch_[mode]["timesteps_per_s"]
                                 for mode in _modes(result) if mode in train and mode in torch_}
    return out


def _lookup(tree: dict, dotted: str):
    for key in dotted.split("."):
        tree = tree[key]
    return tree


def _positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def check_complete(result: dict, parts=PARTS) -> list[str]:
    """The problems of a result (missing parts or fields, non-positive or non-finite numbers)."""
    problems = []
    for part in parts:
        if part not in result:
            problems.append(f"part {part} is missing")
            continue
        fields = REQUIRED.get(part) or [f"{mode}.{name}" for mode in _modes(result)
                                        for name in PER_MODE[part]]
        for field in fields:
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
            elif not _positive(value):
                problems.append(f"{part}.{field} = {value!r} is not a positive number")
    if "train" in parts:
        for mode, variants in result.get("train", {}).get("variants", {}).items():
            for i, variant in enumerate(variants):
                if not _positive(variant.get("timesteps_per_s")):
                    problems.append(f"train.variants.{mode}[{i}] has no timesteps_per_s")
    if "train" in parts and "torch" in parts and "jax_over_torch" not in result.get("derived",
                                                                                     {}):
        problems.append("derived.jax_over_torch is missing")
    return problems


def format_table(result: dict) -> str:
    """Markdown tables of a result (the parts that ran)."""
    s, lines = result["settings"], []
    m = result["machine"]
    lines.append(f"Machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']}"
                 f"{', torch ' + m['torch'] if m.get('torch') else ''}; "
                 f"load average at start {m['load_average_1m_start']:.1f}.")
    lines.append(f"Model: {s['model']}-sized; train step batch {s['batch']} x {s['time']} steps "
                 f"(whole-episode context), median of {s['repeats']} timed steps after "
                 f"{s.get('warmup', 2)} warmup steps; memory allocator of every part: "
                 f"{s.get('malloc', 'system')}.")
    lines.append("")
    train, torch_ = result.get("train"), result.get("torch")
    if train or torch_:
        lines += ["| train step | jaxkart timesteps/s | PyTorch timesteps/s | jaxkart / PyTorch |",
                  "|---|---|---|---|"]
        for mode in _modes(result):
            j = train[mode]["timesteps_per_s"] if train and mode in train else float("nan")
            t = torch_[mode]["timesteps_per_s"] if torch_ and mode in torch_ else float("nan")
            lines.append(f"| {MODE_LABELS[mode]} | {j:.0f} | {t:.0f} | {j / t:.2f}x |")
        lines.append("")
    if train and train.get("variants"):
        lines += ["| train step variants (timed steps alternating) | conv_impl | attention_block "
                  "| timesteps/s | ms per step |", "|---|---|---|---|---|"]
        for mode, variants in train["variants"].items():
            for v in variants:
                lines.append(f"| {MODE_LABELS[mode]} | {v['conv_impl']} | "
                             f"{v['attention_block']} | {v['timesteps_per_s']:.0f} | "
                             f"{1e3 * v['step_s_median']:.1f} |")
        lines.append("")
    flops = result.get("flops")
    if flops:
        lines += ["| FLOP/s of the end-to-end train step | value |", "|---|---|",
                  "| XLA cost analysis, FLOPs per step | "
                  f"{flops['train_step_flops'] / 1e9:.2f} G |",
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
