"""The evaluation's report from its finished runs: statistics per controller, each controller
paired with the coaches run by run, Markdown tables, plots, runs.csv and summary.json.

results.md (and summary.json) pair every controller with the coaches run by run: same seed,
same start perturbation, so the comparison is paired (faster / tied / slower runs, the median
difference, and an exact sign test), which two medians of 20 runs each cannot show. The steps
table's drift share is the fraction of the controller's steps whose executed action drifted
(each run records its drift_steps; "-" for the game AI, whose actions are not seen, and for runs
recorded before the count).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from jaxkart import fileio
from jaxkart.evaluation.protocol import BUILTIN_CONTROLLERS, UNPERTURBED, Protocol

STAT_NAMES = ("mean", "median", "std", "max", "min", "range")
# The references of the paired comparison: the coaches, whose runs are perturbed like a DT's
# (coach_macro: the drift coach with the DTs' drift macro, the line a macro DT imitates).
PAIRED_REFERENCES = ("coach", "coach_drift", "coach_macro")
# The built-in controllers' reference lines in the figures.
REFERENCE_STYLES = {"coach": "tab:green", "coach_drift": "tab:olive", "coach_macro": "tab:purple",
                    "ai": "tab:red"}
CSV_FIELDS = ("controller", "kind", "run", "seed", "perturbed", "perturb_steps",
              "perturb_start", "steps", "return", "finished", "truncated", "rescues",
              "distance", "finish_time", "drift_steps", "checkpoint_step", "wall_s", "steps_per_s",
              "actor_s", "env_s", "machine")


# ----------------------------------------------------------------------------------------------
# Statistics.

def describe(values) -> dict:
    """mean, median, std (population, ddof 0), max, min, range of a list of numbers."""
    x = np.asarray(list(values), np.float64)
    if x.size == 0:
        return {k: None for k in STAT_NAMES}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "std": float(x.std()),
            "max": float(x.max()), "min": float(x.min()), "range": float(x.max() - x.min())}


def summarize(run_records) -> list[dict]:
    """Run records -> one row per controller (in order of first appearance)::

        {"controller", "kind", "runs", "steps": describe(...), "return": describe(...),
         "finish_rate", "mean_rescues", "perturbed_runs", "target_return", "drift_share"}

    drift_share: the steps driven with drift on over all steps of the controller's runs (None
    for the game AI, whose actions are not seen, or if a run's record predates the count).
    """
    by_controller: dict[str, list[dict]] = {}
    for record in run_records:
        by_controller.setdefault(record["controller"], []).append(record)
    rows = []
    for name, records in by_controller.items():
        rows.append({
            "controller": name, "kind": records[0].get("kind"), "runs": len(records),
            "steps": describe(r["steps"] for r in records),
            "return": describe(r["return"] for r in records),
            "finish_rate": float(np.mean([bool(r["finished"]) for r in records])),
            "mean_rescues": float(np.mean([r["rescues"] for r in records])),
            "perturbed_runs": int(sum(bool(r.get("perturbed")) for r in records)),
            "target_return": records[0].get("target_return"),
            "drift_share": _drift_share(records),
        })
    return rows


def _drift_share(records) -> float | None:
    counts = [r.get("drift_steps") for r in records]
    if any(c is None for c in counts):
        return None
    return float(sum(counts) / max(1, sum(r["steps"] for r in records)))


def sign_test_p(wins: int, losses: int) -> float:
    """Two-sided exact sign test (ties dropped): P(a split at least this uneven | p = 1/2)."""
    n = wins + losses
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(wins, losses) + 1))
    return min(1.0, 2.0 * tail / 2.0 ** n)


def paired(run_records, references=PAIRED_REFERENCES) -> list[dict]:
    """Each controller against each reference present, run by run (same seed and perturbation)::

        {"controller", "reference", "pairs", "faster", "tied", "slower",
         "median_difference", "mean_difference", "sign_test_p"}

    difference = the controller's steps - the reference's on the same run. A reference is a
    built-in coach (its kind is its name); only runs that both played perturbed (or both not)
    with the same seed pair up, so the unperturbable game AI pairs with nothing.
    """
    by_controller = _by_controller(run_records)
    rows = []
    for reference in references:
        ref_runs = by_controller.get(reference)
        if ref_runs is None or next(iter(ref_runs.values())).get("kind") != reference:
            continue
        rows += [row for name in by_controller if name != reference
                 for row in [pair(run_records, name, reference, by_controller)] if row]
    return rows


def _by_controller(run_records) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for record in run_records:
        out.setdefault(record["controller"], {})[record["run"]] = record
    return out


def pair(run_records, name: str, reference: str, by_controller=None) -> dict | None:
    """One controller against any other row, run by run (paired() is this against each
    coach); None where they share no run."""
    by_controller = by_controller or _by_controller(run_records)
    runs, ref_runs = by_controller.get(name, {}), by_controller.get(reference, {})
    diffs = [runs[r]["steps"] - ref["steps"] for r, ref in ref_runs.items()
             if r in runs and runs[r].get("seed") == ref.get("seed")
             and bool(runs[r].get("perturbed")) == bool(ref.get("perturbed"))]
    if not diffs:
        return None
    faster, slower = sum(d < 0 for d in diffs), sum(d > 0 for d in diffs)
    return {"controller": name, "reference": reference, "pairs": len(diffs),
            "faster": faster, "tied": len(diffs) - faster - slower,
            "slower": slower, "median_difference": float(np.median(diffs)),
            "mean_difference": float(np.mean(diffs)),
            "sign_test_p": sign_test_p(faster, slower)}


# ----------------------------------------------------------------------------------------------
# Tables.

def _fmt(value, digits=2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return f"{value:.{digits}f}"


def protocol_lines(protocol: Protocol, runs: int) -> list[str]:
    """The protocol in words (under the title of results.md; summary.json's notes)."""
    lines = [f"Track {protocol.track}, {protocol.laps} lap(s), difficulty "
             f"{protocol.difficulty}; {runs} runs per controller, run r uses seed "
             f"{protocol.base_seed} + r; time limit {protocol.max_steps} steps (a run that does "
             f"not finish counts {protocol.max_steps}); DT target return "
             f"{_fmt(float(protocol.target_return))}, lowered by each reward."]
    if protocol.perturb:
        lines.append(f"Start perturbation ON: after the countdown, 1-"
                     f"{protocol.perturb_max_steps} steps (drawn from the run's seed) of random "
                     f"steering at full acceleration, the same for every controller, counted "
                     f"in the steps. The game AI cannot be given actions (pystk2), so its runs "
                     f"are not perturbed; they differ by the race seed.")
    else:
        lines.append("Start perturbation OFF: a deterministic controller drives the same lap "
                     "in every run.")
    return lines


def machine_line(machines: list[str]) -> str:
    """Which machines (`jaxkart.determinism.machine` ids) the runs were played on, in words."""
    if machines == ["unrecorded"]:
        return "The runs do not record their machine (played before it was recorded)."
    if len(machines) == 1:
        return f"Every run was played on machine {machines[0]} (evaluation.json's machines)."
    return (f"The runs come from {len(machines)} machines ({', '.join(machines)}; "
            f"evaluation.json's machines): laps played on different ones may differ "
            f"(jaxkart/determinism.py).")


def markdown_tables(rows: list[dict], unperturbed: list[dict], protocol: Protocol,
                    runs: int, pairs: list[dict] | None = None,
                    machines: list[str] | None = None) -> str:
    """The results as Markdown: steps (Table 7), returns, each controller against the coaches
    run by run (`paired`), and the unperturbed lap."""
    out = [f"# Evaluation on {protocol.track}", ""]
    out += [f"{line}  " for line in protocol_lines(protocol, runs)]
    if machines:
        out.append(f"{machine_line(machines)}  ")
    out.append("")
    out += ["## Steps (Table 7)", "",
            "| Controller | Runs | Mean | Median | Std | Max | Min | Range | Finish rate "
            "| Mean rescues | Drift share |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        s = row["steps"]
        out.append(f"| {row['controller']} | {row['runs']} | "
                   + " | ".join(_fmt(s[k]) for k in STAT_NAMES)
                   + f" | {row['finish_rate']:.2f} | {row['mean_rescues']:.2f} | "
                   + f"{_fmt(row.get('drift_share'), 3)} |")
    own = [f"{row['controller']} {_fmt(float(row['target_return']))}" for row in rows
           if row.get("target_return") is not None
           and float(row["target_return"]) != float(protocol.target_return)]
    if own:
        out += ["", "Target returns other than the protocol's: " + ", ".join(own) + "."]
    out += ["", "## Returns", "",
            "| Controller | Mean | Median | Std | Max | Min | Range |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        r = row["return"]
        out.append(f"| {row['controller']} | " + " | ".join(_fmt(r[k]) for k in STAT_NAMES)
                   + " |")
    if pairs:
        out += ["", "## Paired with the coaches (same seed and start perturbation)", "",
                "Steps of the controller minus the coach's on the same run. Faster / tied / "
                "slower count runs; p: two-sided exact sign test over the untied runs.", "",
                "| Controller | Reference | Runs | Faster | Tied | Slower | Median difference "
                "| Mean difference | p |",
                "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for pair in pairs:
            out.append(f"| {pair['controller']} | {pair['reference']} | {pair['pairs']} | "
                       f"{pair['faster']} | {pair['tied']} | {pair['slower']} | "
                       f"{_fmt(pair['median_difference'], 1)} | "
                       f"{_fmt(pair['mean_difference'], 2)} | {pair['sign_test_p']:.3g} |")
    title = (f"## Unperturbed lap (seed {protocol.base_seed}, no perturbation)"
             + ("" if protocol.perturb else ": run 0 above"))
    out += ["", title, "", "| Controller | Steps | Return | Finished | Rescues |",
            "| --- | --- | --- | --- | --- |"]
    for record in unperturbed:
        out.append(f"| {record['controller']} | {record['steps']} | {record['return']:.2f} | "
                   f"{'yes' if record['finished'] else 'no'} | {record['rescues']} |")
    return "\n".join(out) + "\n"


def write_markdown(path, rows, unperturbed, protocol: Protocol, runs: int,
                   pairs: list[dict] | None = None, machines: list[str] | None = None) -> str:
    text = markdown_tables(rows, unperturbed, protocol, runs, pairs, machines)
    fileio.write_text(path, text)
    return text


# ----------------------------------------------------------------------------------------------
# Plots and files.

def plot_bars(rows: list[dict], key: str, path, ylabel: str, title: str | None = None) -> None:
    """Horizontal bars of the median of `key` ("steps" or "return") per controller, in table
    order, with min/max whiskers and the median written at each bar; dashed lines mark the
    built-in controllers (coach, coach_drift, ai) so every other bar reads against them. The
    axis starts near the smallest minimum, not at 0, so close medians stay apart (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [row["controller"] for row in rows]
    medians = np.array([row[key]["median"] for row in rows], np.float64)
    mins = np.array([row[key]["min"] for row in rows], np.float64)
    maxs = np.array([row[key]["max"] for row in rows], np.float64)
    y = np.arange(len(rows))[::-1]  # the first row on top
    fig, ax = plt.subplots(figsize=(8.0, max(2.5, 0.38 * len(rows) + 1.2)), dpi=110)
    colors = ["tab:gray" if row.get("kind") in BUILTIN_CONTROLLERS else "tab:blue"
              for row in rows]
    span = float(np.nanmax(maxs) - np.nanmin(mins)) or 1.0
    left = float(np.nanmin(mins)) - 0.08 * span
    ax.barh(y, medians - left, left=left, color=colors, alpha=0.85, height=0.7)
    ax.errorbar(medians, y, xerr=[medians - mins, maxs - medians], fmt="none", ecolor="black",
                elinewidth=1.0, capsize=3)
    for yi, value in zip(y, medians, strict=True):
        ax.annotate(_fmt(float(value), 1), (left + 0.01 * span, yi), ha="left", va="center",
                    fontsize=8, color="white", fontweight="bold")
    for row, value in zip(rows, medians, strict=True):
        if row["controller"] in REFERENCE_STYLES and row.get("kind") == row["controller"]:
            ax.axvline(value, color=REFERENCE_STYLES[row["controller"]], linestyle="--",
                       linewidth=1.0, label=f"{row['controller']} median {_fmt(float(value), 1)}")
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlim(left, float(np.nanmax(maxs)) + 0.03 * span)
    ax.set_xlabel(ylabel)
    ax.set_title(title or f"median {key} (whiskers: min / max)", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3,
                  frameon=False)
    fig.tight_layout()
    fileio.save_figure(fig, path, format="png")
    plt.close(fig)


def write_runs_csv(path, records) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, CSV_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for record in records:
        writer.writerow(record)
    fileio.write_text(path, buffer.getvalue())


def write_results(out, run_records, unperturbed, protocol: Protocol, runs: int,
                  controllers: dict | None = None, videos: dict | None = None) -> dict:
    """Writes runs.csv, summary.json, results.md and the two plots; returns the summary."""
    out = Path(out)
    rows = summarize(run_records)
    pairs = paired(run_records)
    # a run read back from a runs.csv whose machine cell is empty has machine None
    machines = sorted({r.get("machine") or "unrecorded" for r in list(run_records) + unperturbed})
    write_runs_csv(out / "runs.csv", list(run_records) + [
        r for r in unperturbed if r.get("run") == UNPERTURBED])
    markdown = write_markdown(out / "results.md", rows, unperturbed, protocol, runs, pairs,
                              machines)
    plot_bars(rows, "steps", out / "median_steps.png", "steps (lower is faster)",
              f"median steps, {runs} runs on {protocol.track} (whiskers: min, max)")
    plot_bars(rows, "return", out / "median_return.png", "return",
              f"median return, {runs} runs on {protocol.track} (whiskers: min, max)")
    summary = {"protocol": protocol.to_dict(), "runs_per_controller": runs,
               "controllers": controllers or {}, "table": rows, "paired": pairs,
               "unperturbed": [{k: r[k] for k in ("controller", "seed", "steps", "return",
                                                  "finished", "rescues")}
                               for r in unperturbed],
               "unperturbed_source": "extra run" if protocol.perturb else "run 0",
               "std": "population (ddof=0)", "videos": videos or {}, "machines": machines,
               "notes": protocol_lines(protocol, runs), "markdown": markdown}
    fileio.write_json(out / "summary.json", summary)
    return summary
