"""Training metrics: one JSON object per line in <workdir>/metrics.jsonl, and a PNG of the curves.

Keys are namespaced: `train/loss`, `train/loss_steer`, `val/loss`, `perf/timesteps_per_s`,
`perf/learning_rate`, ...; every record has the integer `step` it was measured at.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path

from jaxkart import fileio

METRICS_FILE = "metrics.jsonl"
PLOT_FILE = "learning_curves.png"
TENSORBOARD_DIR = "tensorboard"  # <workdir>/tensorboard/: `tensorboard --logdir <workdir>`


class MetricsWriter:
    """Appends records to a JSON-lines file, flushed after every write (safe to kill).

    enabled=False: writes nothing (a training process other than process 0)."""

    def __init__(self, path: str | os.PathLike, enabled: bool = True):
        self.path = Path(path)
        self.enabled = enabled
        if enabled:
            self.path.parent.mkdir(parents=True, exist_ok=True)

    def truncate_after(self, step: int) -> None:
        """Drops records of steps after `step` (written after the checkpoint a run resumes from)."""
        if not self.enabled or not self.path.exists():
            return
        records = [r for r in read_metrics(self.path) if r["step"] <= step]
        fileio.write_lines(self.path, [json.dumps(record) for record in records])

    def write(self, step: int, scalars: Mapping[str, float]) -> None:
        if not self.enabled:
            return
        record = {"step": int(step)}
        record.update({k: _to_json_number(v) for k, v in scalars.items()})
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()


def _to_json_number(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """All records of a metrics file (a partial last line from a killed run is skipped)."""
    records = []
    with open(path) as f:
        for line in f:
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


def plot_learning_curves(metrics_path: str | os.PathLike, png_path: str | os.PathLike) -> Path:
    """Plots every `train/loss*` and `val/loss*` series against step (log scale), and the
    learning rate, into one PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    series: dict[str, tuple[list, list]] = {}
    for record in records:
        for key, value in record.items():
            if key != "step" and value is not None:
                steps, values = series.setdefault(key, ([], []))
                steps.append(record["step"])
                values.append(value)
    loss_keys = sorted(k for k in series if k.split("/")[-1].startswith("loss"))
    fig, (ax_loss, ax_lr) = plt.subplots(2, 1, figsize=(8, 7), sharex=True,
                                         gridspec_kw={"height_ratios": [3, 1]})
    for key in loss_keys:
        steps, values = series[key]
        style = "-" if key.endswith("/loss") else ":"
        ax_loss.plot(steps, values, style, label=key, marker="o" if len(steps) < 3 else None)
    if loss_keys and all(v > 0 for k in loss_keys for v in series[k][1]):
        ax_loss.set_yscale("log")
    ax_loss.set_ylabel("loss")
    ax_loss.grid(alpha=0.3)
    if loss_keys:
        ax_loss.legend(fontsize=8)
    if "perf/learning_rate" in series:
        ax_lr.plot(*series["perf/learning_rate"])
    ax_lr.set_ylabel("learning rate")
    ax_lr.set_xlabel("step")
    ax_lr.grid(alpha=0.3)
    fig.tight_layout()
    png_path = Path(png_path)
    fileio.save_figure(fig, png_path, dpi=100)
    plt.close(fig)
    return png_path


def write_tensorboard(metrics_path: str | os.PathLike, log_dir: str | os.PathLike) -> Path:
    """Rewrites `log_dir`'s TensorBoard event file from metrics.jsonl (tensorboardX).

    The events are a function of metrics.jsonl, so a resumed run (whose metrics are truncated
    to its checkpoint) never shows a step twice: the old file is replaced, not appended to.
    """
    from tensorboardX import SummaryWriter

    log_dir = Path(log_dir)
    staging = log_dir.with_name(f".{log_dir.name}.tmp-{os.getpid()}")
    if staging.exists():
        for old in staging.iterdir():
            old.unlink()
    writer = SummaryWriter(logdir=str(staging), flush_secs=3600)
    for record in read_metrics(metrics_path):
        step = int(record["step"])
        for key, value in record.items():
            if key != "step" and isinstance(value, int | float) and math.isfinite(value):
                writer.add_scalar(key, float(value), step)
    writer.close()
    if log_dir.exists():
        for old in log_dir.iterdir():
            old.unlink()
        log_dir.rmdir()
    staging.rename(log_dir)
    return log_dir
