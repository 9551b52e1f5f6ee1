"""One report from several evaluations of the same protocol, checked run by run.

    python -m jaxkart.evaluation.merge results/lighthouse runs/closed_loop/eval \
        --out results/lighthouse

Each input is an evaluation's report directory (its `runs.csv` and `summary.json`, as
`evaluate.py` writes them; the run records need not be there any more). Every episode depends
on its seed alone, so the rows of two evaluations of one protocol compare as if they had been
played in one, provided the games played alike. The merge checks that on what the inputs share:
the protocol and the number of runs must be equal, and every controller found in two inputs
(the coaches and the AI, which every evaluation plays) must have the same spec and the same
runs: seed, perturbation, steps, return, finish, rescues, distance, drift steps, run for run.
Anything else is refused, one line, and nothing is written. The output is the report
`evaluate.py` writes (runs.csv, summary.json, results.md, the two plots) over the union of
the rows, in the order the inputs give them; `summary.json` names the inputs (`merged_from`).
The output may be one of the inputs (its rows are kept: the union holds them).
`--rename OLD=NEW` (repeatable) gives a row another name in every input before they are
compared, so it stands in its place under the new name; if another input holds a row of that
name, the two are checked as any shared row is. A name in no input, or a new name that its
own input already holds, is refused.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
from pathlib import Path

from jaxkart import fileio
from jaxkart.evaluation.protocol import UNPERTURBED, EvaluationError, Protocol
from jaxkart.evaluation.report import write_results

# What a run is, for the check (timings and the machine's name may differ between two plays).
SAME_FIELDS = ("run", "seed", "perturbed", "perturb_steps", "perturb_start", "steps", "return",
               "finished", "truncated", "rescues", "distance", "finish_time", "drift_steps",
               "checkpoint_step")
INTS = ("seed", "perturb_steps", "perturb_start", "steps", "rescues", "drift_steps",
        "checkpoint_step")
FLOATS = ("return", "distance", "finish_time", "wall_s", "steps_per_s", "actor_s", "env_s")
BOOLS = ("perturbed", "finished", "truncated")


def _typed(row: dict) -> dict:
    """A runs.csv row as the run record it was written from (empty cells: None)."""
    out = dict(row)
    for key, value in row.items():
        if value == "":
            out[key] = None
        elif key in INTS:
            out[key] = int(value)
        elif key in FLOATS:
            out[key] = float(value)
        elif key in BOOLS:
            out[key] = value == "True"
    out["run"] = row["run"] if row["run"] == UNPERTURBED else int(row["run"])
    return out


def read_report(path) -> tuple[dict, list[dict]]:
    """An evaluation report's summary.json and its runs.csv rows (as strings)."""
    path = Path(path)
    for name in ("summary.json", "runs.csv"):
        if not (path / name).is_file():
            raise EvaluationError(f"{path} has no {name}: give an evaluation's output "
                                  f"directory (evaluate.py --out)")
    summary = json.loads((path / "summary.json").read_text())
    with open(path / "runs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return summary, rows


def _renamed(path, summary: dict, rows: list[dict], renames: dict) -> tuple[dict, list[dict]]:
    """One input's summary and rows with the rows of `renames` (old: new) renamed, before any
    comparison: a renamed row that another input holds under its new name is checked against
    it as every shared row is."""
    names = {r["controller"] for r in summary["table"]}
    for old, new in renames.items():
        if old in names and new in names and new not in renames:
            raise EvaluationError(f"--rename {old}={new}: {path} already has a row {new!r}; "
                                  f"rename that row too, or pick another name")
    name = lambda k: renames.get(k, k)  # noqa: E731
    summary = dict(summary, table=[dict(r, controller=name(r["controller"]))
                                   for r in summary["table"]],
                   controllers={name(k): v for k, v in summary["controllers"].items()})
    return summary, [dict(r, controller=name(r["controller"])) for r in rows]


def merge(inputs, out, renames: dict | None = None) -> dict:
    """Checks the inputs against each other, writes the merged report to `out` (the rows of
    `renames`, old: new, under their new names); its summary."""
    if len(inputs) < 2:
        raise EvaluationError("give at least two evaluation directories to merge")
    renames = renames or {}
    if len(set(renames.values())) < len(renames):
        raise EvaluationError("--rename: two rows renamed to one name")
    raw = [(Path(p), *read_report(p)) for p in inputs]
    for old, new in renames.items():
        if not any(old in summary["controllers"] for _, summary, _ in raw):
            raise EvaluationError(f"--rename {old}={new}: no row {old!r} in the inputs")
    reports = [(path, *_renamed(path, summary, rows, renames)) for path, summary, rows in raw]
    first, summary0, _ = reports[0]
    protocol, runs = summary0["protocol"], summary0["runs_per_controller"]
    specs, rows_of, source, targets, shared = {}, {}, {}, {}, set()
    for path, summary, rows in reports:
        if summary["protocol"] != protocol or summary["runs_per_controller"] != runs:
            raise EvaluationError(
                f"{path} was evaluated with another protocol than {first} ({summary['protocol']}"
                f", {summary['runs_per_controller']} runs, against {protocol}, {runs} runs): only "
                f"evaluations of one protocol merge")
        by_controller: dict[str, list[dict]] = {}
        for row in rows:
            by_controller.setdefault(row["controller"], []).append(row)
        for row in summary["table"]:
            targets.setdefault(row["controller"], row.get("target_return"))
        for name, mine in by_controller.items():
            spec = summary["controllers"].get(name)
            if name not in rows_of:
                specs[name], rows_of[name], source[name] = spec, mine, path
                continue
            shared.add(name)
            if spec != specs[name]:
                raise EvaluationError(
                    f"{name} is a different controller in {source[name]} and in {path} "
                    f"({specs[name]} against {spec}): rename one of them")
            ours = {r["run"]: [r[k] for k in SAME_FIELDS] for r in rows_of[name]}
            theirs = {r["run"]: [r[k] for k in SAME_FIELDS] for r in mine}
            if ours != theirs:
                differ = sorted(k for k in set(ours) | set(theirs)
                                if ours.get(k) != theirs.get(k))
                raise EvaluationError(
                    f"{name}'s runs differ between {source[name]} and {path} (runs "
                    f"{', '.join(differ[:5])}{' ...' if len(differ) > 5 else ''}): the two "
                    f"evaluations did not play alike, so their rows do not compare; evaluate "
                    f"the rows again in one directory")
    records, unperturbed = [], []
    for name, rows in rows_of.items():
        for row in rows:
            record = dict(_typed(row), target_return=targets.get(name))
            (unperturbed if record["run"] == UNPERTURBED else records).append(record)
    fields = dict(protocol)
    fields.pop("format_version", None)
    # Every file is written to a staging directory first, then moved into `out` one by one:
    # a failure while writing (out may be one of the inputs) leaves `out` as it was.
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.merge.{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        summary = _write_merged(staging, records, unperturbed, Protocol(**fields), runs, specs,
                                reports, shared, renames)
        for path in sorted(staging.iterdir()):
            os.replace(path, out / path.name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return summary


def _write_merged(out: Path, records, unperturbed, protocol: Protocol, runs: int, specs,
                  reports, shared, renames) -> dict:
    out.mkdir(parents=True)
    summary = write_results(out, records, unperturbed, protocol, runs, controllers=specs)
    summary["merged_from"] = [str(p) for p, _, _ in reports]
    summary["markdown"] += (
        f"\nMerged from {', '.join(summary['merged_from'])} (`python -m jaxkart.evaluation.merge`):"
        f" the rows they share ({', '.join(sorted(shared)) or 'none'}) played alike, run for run.\n"
        + (f"Renamed: {', '.join(f'{a} -> {b}' for a, b in renames.items())}.\n" if renames
           else ""))
    fileio.write_text(out / "results.md", summary["markdown"])
    fileio.write_json(out / "summary.json", summary)
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("inputs", nargs="+", help="evaluation output directories")
    parser.add_argument("--out", required=True, help="where the merged report goes")
    parser.add_argument("--rename", action="append", default=[], metavar="OLD=NEW",
                        help="a row's name in the output (repeatable)")
    args = parser.parse_args(argv)
    renames = {}
    for item in args.rename:
        old, sep, new = item.partition("=")
        if not sep or not old or not new or old in renames:
            sys.exit(f"merge: error: --rename takes OLD=NEW, each row once, not {item!r}")
        renames[old] = new
    out = Path(args.out)
    if (out.exists() and any(out.iterdir())
            and out.resolve() not in {Path(p).resolve() for p in args.inputs}):
        sys.exit(f"merge: error: {out} is not empty and not one of the inputs: give a new "
                 f"directory, or one of the inputs to update it")
    try:
        summary = merge(args.inputs, out, renames)
    except EvaluationError as e:
        sys.exit(f"merge: error: {e}")
    print(summary["markdown"])
    print(f"merge: wrote {out / 'results.md'}, runs.csv, summary.json and the two plots "
          f"({len(summary['table'])} rows from {len(args.inputs)} evaluations)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
