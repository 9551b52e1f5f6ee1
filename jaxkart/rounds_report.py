"""The closed-loop experiment's report: each model's laps round by round (a figure and a table),
what each round's data looks like, and how long each stage took.

    python -m jaxkart.rounds_report --eval runs/closed_loop/eval --stores data/closed_loop \\
        --log logs/lane_planner.log --log logs/lane_dt.log --out results/closed_loop

Rows of the evaluation named <Family>_r<N>[_<variant>] (Planner_r0, DriftModel_r2_expert) are
grouped by family and variant and ordered by round N; coach, coach_drift and ai are the
reference lines. `--series NAME=ROW0,ROW1,...` names a lane's rows round by round instead (rows
named otherwise, such as a round 0 from another experiment); given, only the series are drawn.
Stage times come from jaxkart.experiment's runs/experiment_times.jsonl and
from experiment logs ("== <stage>: exit <code> after <N> s").
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from collections import defaultdict
from pathlib import Path

from jaxkart import dataset_stats, fileio
from jaxkart.evaluation.report import REFERENCE_STYLES

ROW = re.compile(r"^(?P<family>[A-Za-z]+)_r(?P<round>\d+)(?:_(?P<variant>\w+))?$")
LOG_LINE = re.compile(r"^== (?P<stage>\S+): exit (?P<code>-?\d+) after (?P<seconds>\d+) s$")
REFERENCES = ("coach", "coach_drift", "coach_macro", "ai")


def rounds_by_family(table: list[dict]) -> dict[str, list[tuple[int, dict]]]:
    """{"Planner": [(0, row), (1, row), ...], "DriftModel_expert": [...]} from summary rows."""
    families = defaultdict(list)
    for row in table:
        match = ROW.match(row["controller"])
        if match:
            key = match["family"] + (f"_{match['variant']}" if match["variant"] else "")
            families[key].append((int(match["round"]), row))
    for key in families:
        families[key].sort(key=lambda item: item[0])
    # A variant's round 0 is its family's round 0 (both start from the same offline model).
    for key in list(families):
        base = key.split("_")[0]
        if key != base and base in families and families[key][0][0] > 0:
            families[key] = [r for r in families[base] if r[0] == 0] + families[key]
    return dict(families)


def series_families(table: list[dict], series: list[str]) -> dict[str, list[tuple[int, dict]]]:
    """{NAME: [(0, row), (1, row), ...]} from "NAME=ROW0,ROW1,..." (round i: the i-th row)."""
    rows = {row["controller"]: row for row in table}
    families = {}
    for spec in series:
        name, sep, names = spec.partition("=")
        members = [n for n in names.split(",") if n]
        if not sep or not name or not members:
            raise ValueError(f"--series {spec!r} is not NAME=ROW0,ROW1,...")
        missing = [n for n in members if n not in rows]
        if missing:
            raise ValueError(f"--series {name}: the evaluation has no row {', '.join(missing)}")
        families[name] = [(i, rows[n]) for i, n in enumerate(members)]
    return families


def stage_times(times_file: Path | None, logs: list[Path]) -> dict[str, float]:
    """The longest successful run of each stage, in seconds (a rerun of a finished stage is
    only its quick check)."""
    seconds: dict[str, float] = {}

    def keep(stage, value):
        seconds[stage] = max(seconds.get(stage, 0.0), float(value))

    if times_file is not None and times_file.exists():
        for line in times_file.read_text().splitlines():
            record = json.loads(line)
            if record.get("exit") == 0:
                keep(record["stage"], record["seconds"])
    for log in logs:
        for line in log.read_text(errors="replace").splitlines():
            match = LOG_LINE.match(line.strip())
            if match and int(match["code"]) == 0:
                keep(match["stage"], match["seconds"])
    return seconds


DEFAULT_TITLE = "closed-loop rounds on lighthouse (round 0: the coach's data only)"


def plot(families, references: dict[str, dict], path: Path, *, goal: float | None = None,
         title: str = DEFAULT_TITLE) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_steps, ax_finish) = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for key, rows in sorted(families.items()):
        rounds = [r for r, _ in rows]
        ax_steps.plot(rounds, [row["steps"]["median"] for _, row in rows], "o-", label=key)
        ax_finish.plot(rounds, [row["finish_rate"] for _, row in rows], "o-", label=key)
    for name, row in references.items():
        ax_steps.axhline(row["steps"]["median"], color=REFERENCE_STYLES[name], linestyle="--",
                         linewidth=1, label=f"{name} {row['steps']['median']:g}")
    if goal is not None:
        ax_steps.axhline(goal, color="black", linestyle=":", linewidth=1.2, label=f"goal {goal:g}")
    ax_steps.set_xlabel("round")
    ax_steps.set_ylabel("median steps per lap (20 runs; 850 = not finished)")
    ax_finish.set_xlabel("round")
    ax_finish.set_ylabel("finish rate")
    ax_finish.set_ylim(-0.05, 1.05)
    for ax in (ax_steps, ax_finish):
        ax.grid(alpha=0.3)
        ax.xaxis.get_major_locator().set_params(integer=True)
    ax_steps.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fileio.save_figure(fig, path)
    plt.close(fig)


def paired_with(summary: dict, controller: str, reference: str) -> dict | None:
    for pair in summary.get("paired", []):
        if pair.get("controller") == controller and pair.get("reference") == reference:
            return pair
    return None


def markdown(summary: dict, families, store_rows: list[dict], times: dict[str, float],
             goal: float | None = None) -> str:
    out = ["# Closed-loop rounds on lighthouse", "",
           "Made by `python -m jaxkart.rounds_report` from the evaluation below (20 runs per row, "
           "seeds 1234+, the same evaluation for every row) and the rounds' episode stores.", "",
           "## Laps per round", ""]
    if goal is not None:
        met = [f"{key} (round {rows[-1][0]})" for key, rows in sorted(families.items())
               if rows[-1][1]["steps"]["median"] <= goal and rows[-1][1]["finish_rate"] == 1.0]
        out += [f"Goal: a median of at most {goal:g} steps with every lap finished. Met at the "
                f"last round by: {', '.join(met) if met else 'none'}.", ""]
    out += ["| Model | Round | Median | Mean | Min | Finish rate | Mean rescues | Drift share | "
            "vs coach_drift (faster/tied/slower, p) |", "|---" * 9 + "|"]
    for key, rows in sorted(families.items()):
        for round_, row in rows:
            pair = paired_with(summary, row["controller"], "coach_drift")
            vs = (f"{pair['faster']}/{pair['tied']}/{pair['slower']}, p={pair['sign_test_p']:.3g}"
                  if pair else "-")
            drift = row.get("drift_share")
            out.append(f"| {key} | {round_} | {row['steps']['median']:g} | "
                       f"{row['steps']['mean']:.1f} | {row['steps']['min']:g} | "
                       f"{row['finish_rate']:.2f} | {row['mean_rescues']:.2f} | "
                       f"{'-' if drift is None else f'{drift:.3f}'} | {vs} |")
    for row in summary["table"]:
        if row["controller"] in REFERENCES:
            out.append(f"| {row['controller']} | - | {row['steps']['median']:g} | "
                       f"{row['steps']['mean']:.1f} | {row['steps']['min']:g} | "
                       f"{row['finish_rate']:.2f} | {row['mean_rescues']:.2f} | - | - |")
    out += ["", "## Each round's data", "",
            "Episodes driven by the learner of the round before (mixed with the coach by "
            "DAgger's beta for the planner; alone for the DriftModel), every step labelled by "
            "the coach. Steps of finished episodes.", "", dataset_stats.markdown(store_rows)]
    if times:
        out += ["", "## Time per stage (this machine, 2 cores; the longest successful run of each)", "",
                "| stage | minutes |", "|---|---|"]
        out += [f"| {stage} | {seconds / 60:.1f} |" for stage, seconds in times.items()]
    return "\n".join(out) + "\n"


def relative_workdirs(summary: dict) -> dict:
    """summary.json with every controller's workdir relative to the repository."""
    root = Path.cwd()
    for described in summary.get("controllers", {}).values():
        workdir = described.get("workdir")
        if workdir and Path(workdir).is_absolute():
            try:
                described["workdir"] = Path(workdir).relative_to(root).as_posix()
            except ValueError:
                pass
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--eval", required=True, help="the rounds' evaluation directory")
    parser.add_argument("--stores", help="directory holding the rounds' episode stores")
    parser.add_argument("--store", action="append", default=[],
                        help="one round's episode store (instead of, or beside, --stores)")
    parser.add_argument("--series", action="append", default=[],
                        help="NAME=ROW0,ROW1,...: a lane's rows, round by round")
    parser.add_argument("--times", default="runs/experiment_times.jsonl")
    parser.add_argument("--log", action="append", default=[], help="an experiment log")
    parser.add_argument("--out", required=True, help="where to write the report")
    parser.add_argument("--goal", type=float, help="a goal's median steps, drawn as a line")
    parser.add_argument("--title", default=DEFAULT_TITLE, help="the figure's title")
    args = parser.parse_args(argv)
    source, out = Path(args.eval), Path(args.out)
    if not (source / "summary.json").exists():
        print(f"rounds_report: error: no summary.json in {source}: run the evaluation first",
              file=sys.stderr)
        return 2
    summary = relative_workdirs(json.loads((source / "summary.json").read_text()))
    try:
        families = (series_families(summary["table"], args.series) if args.series
                    else rounds_by_family(summary["table"]))
    except ValueError as e:
        print(f"rounds_report: error: {e}", file=sys.stderr)
        return 2
    references = {r["controller"]: r for r in summary["table"] if r["controller"] in REFERENCES}
    store_rows = []
    stores = [str(p) for p in sorted(Path(args.stores).iterdir())
              if p.is_dir()] if args.stores else []
    for store in stores + args.store:
        store_rows += [r for r in dataset_stats.store_rows(store) if r["controller"] == "all"]
    times = stage_times(Path(args.times), [Path(p) for p in args.log])
    out.mkdir(parents=True, exist_ok=True)
    plot(families, references, out / "rounds.png", goal=args.goal, title=args.title)
    fileio.write_text(out / "rounds.md", markdown(summary, families, store_rows, times, args.goal))
    fileio.write_json(out / "summary.json", summary)
    for name in ("results.md", "runs.csv", "median_steps.png", "median_return.png"):
        if (source / name).exists():
            shutil.copyfile(source / name, out / name)
    print(f"rounds_report: wrote {out}/rounds.md, rounds.png, summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
