"""One table and one figure over many tracks' evaluations (one evaluate.py --out per track).

    python -m jaxkart.track_report --evals runs/tracks/eval --out results/tracks \
        [--train lighthouse,zengarden,...]

Reads every `<evals>/<track>/summary.json`, and writes `<out>/results.md` (per track and
controller: median steps, finish rate, and the median against the game AI's), `<out>/results.json`
and `<out>/median_steps.png` (each controller's median per track as a share of the AI's,
training tracks first). Controllers are whatever the evaluations hold, so a model's rows appear
beside the coaches' once it is evaluated there.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from jaxkart import fileio

REFERENCE = "ai"


def read_tracks(evals: Path) -> dict[str, dict]:
    """{track: summary.json} for every evaluation directory under `evals` that has one."""
    if not evals.is_dir():
        raise SystemExit(f"error: {evals} is not a directory of per-track evaluations")
    out = {}
    for path in sorted(evals.glob("*/summary.json")):
        summary = json.loads(path.read_text())
        out[summary["protocol"]["track"]] = summary
    if not out:
        raise SystemExit(f"error: no <track>/summary.json under {evals}: run the evaluations "
                         f"first (python -m jaxkart.experiment configs/tracks/baselines.py)")
    return out


def rows(summaries: dict[str, dict], train: set[str]) -> list[dict]:
    """One row per (track, controller): training tracks first, then by name."""
    out = []
    for track in sorted(summaries, key=lambda t: (t not in train, t)):
        summary = summaries[track]
        table = {row["controller"]: row for row in summary["table"]}
        reference = table.get(REFERENCE, {}).get("steps", {}).get("median")
        for name, row in table.items():
            median = row["steps"]["median"]
            out.append({"track": track, "split": "train" if track in train else "held out",
                        "controller": name, "runs": row["runs"], "median": median,
                        "finish_rate": row["finish_rate"],
                        "time_limit": summary["protocol"]["max_steps"],
                        "base_seed": summary["protocol"].get("base_seed"),
                        "vs_ai": None if not reference else median / reference})
    return out


def _settings(table: list[dict]) -> str:
    """How the evaluations were played, from their rows: "20 runs, race seeds 1234+"."""
    runs = sorted({r["runs"] for r in table})
    seeds = sorted({r["base_seed"] for r in table if r.get("base_seed") is not None})
    out = "/".join(str(n) for n in runs) + " runs a controller"
    return out + (", race seeds " + "/".join(f"{s}+" for s in seeds) if seeds else "")


def markdown(table: list[dict], controllers: list[str]) -> str:
    lines = ["# Every race track", "",
             "Made by `python -m jaxkart.track_report` from one evaluation per track "
             f"({_settings(table)}; the protocol is 20 runs, seeds 1234+, start perturbation; "
             "the time limit 850 steps per 880 m of lap). Per controller: median steps / finish "
             "rate; in brackets the median as a share of the game AI's.", "",
             "| track | split | limit | " + " | ".join(controllers) + " |",
             "|---|---|---|" + "---|" * len(controllers)]
    by_track: dict[str, dict] = {}
    for row in table:
        by_track.setdefault(row["track"], {})[row["controller"]] = row
    for track, cells in by_track.items():
        first = next(iter(cells.values()))
        out = []
        for name in controllers:
            row = cells.get(name)
            if row is None:
                out.append("-")
                continue
            share = "" if row["vs_ai"] is None or name == REFERENCE else f" ({row['vs_ai']:.3f})"
            out.append(f"{row['median']:g} / {row['finish_rate']:.2f}{share}")
        lines.append(f"| {track} | {first['split']} | {first['time_limit']} | "
                     + " | ".join(out) + " |")
    lines += ["", "## Finish rates", ""]
    for name in controllers:
        mine = [r for r in table if r["controller"] == name]
        full = [r["track"] for r in mine if r["finish_rate"] == 1.0]
        short = sorted({r["track"] for r in mine} - set(full))
        lines.append(f"- {name}: every run finished on {len(full)} of {len(mine)} tracks"
                     + (f" (not on {', '.join(short)})" if short else ""))
    return "\n".join(lines) + "\n"


def plot(table: list[dict], controllers: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tracks = list(dict.fromkeys(r["track"] for r in table))
    split = {r["track"]: r["split"] for r in table}
    shown = [c for c in controllers if c != REFERENCE]
    fig, ax = plt.subplots(figsize=(max(8.0, 0.55 * len(tracks) + 2), 4.2), dpi=110)
    width = 0.8 / max(1, len(shown))
    cells = {(r["track"], r["controller"]): r for r in table}
    for i, name in enumerate(shown):
        values = [cells[(t, name)]["vs_ai"] if (t, name) in cells and
                  cells[(t, name)]["vs_ai"] is not None else np.nan for t in tracks]
        ax.bar(np.arange(len(tracks)) + (i - (len(shown) - 1) / 2) * width, values, width,
               label=name)
    ax.axhline(1.0, color="tab:red", linestyle="--", linewidth=1, label="game AI")
    labels = [f"{t}{' *' if split[t] == 'train' else ''}" for t in tracks]
    ax.set_xticks(np.arange(len(tracks)), labels, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("median steps / the AI's (lower is faster)")
    ax.set_title("median steps per track against the game AI (* training track)")
    finite = [r["vs_ai"] for r in table if r["vs_ai"] is not None]
    if finite:
        ax.set_ylim(max(0.0, min(finite) - 0.05), max(finite) + 0.05)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.005, 1.0), frameon=False)
    fig.tight_layout()
    fileio.save_figure(fig, path, format="png")
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--evals", required=True, help="directory of <track>/ evaluations")
    parser.add_argument("--out", required=True, help="where results.md and the figure go")
    parser.add_argument("--train", default="", help="comma-separated training tracks")
    args = parser.parse_args(argv)
    summaries = read_tracks(Path(args.evals))
    train = {t for t in args.train.split(",") if t}
    table = rows(summaries, train)
    controllers = list(dict.fromkeys(r["controller"] for r in table))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fileio.write_text(out / "results.md", markdown(table, controllers))
    fileio.write_json(out / "results.json", {"rows": table, "train": sorted(train)})
    plot(table, controllers, out / "median_steps.png")
    print(f"{len(summaries)} tracks: {out / 'results.md'}, {out / 'median_steps.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
