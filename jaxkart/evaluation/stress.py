"""Does a loaded machine play the same laps as a quiet one? Repeats an evaluation under load and
compares every lap, frame by frame, with a quiet reference.

    python -m jaxkart.evaluation.stress --controller shipped=dt:results/lighthouse/model \
        --conditions quiet,busy4,busy4_lp2 --repeats 3 --runs 20 --out runs/stress

A condition is `quiet` or `busyN` (N processes spinning on the CPU beside the evaluation's
workers), optionally with `_lpM` (LP_NUM_THREADS=M in the workers: llvmpipe with M rasterizer
threads; without it, the project's pin, none: jaxkart.determinism). The first condition is the
reference, played once; every other one `--repeats` times, the repeats interleaved (condition A, B, A, B, ...) so a drift of the machine hits both
alike. Each play is an ordinary evaluation (evaluate.py's protocol, `--workers` workers) in
`out/<condition>_<i>`, resumable as evaluations are: rerunning the command plays only what is
missing. Then every run is compared with the reference's (jaxkart.evaluation.compare: every
field, the digests of every frame, of the state observed and of the actions, marked every
step by default), and `out/stress.json` and `out/stress.md` say, per condition, how many laps
differ in their frames, their state, their actions and their steps, with the step at which
each stream first parted and which race of its worker each play was.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import subprocess
import sys
from pathlib import Path

from jaxkart import fileio
from jaxkart.evaluation.compare import STREAMS, comparable, parting_step, read_records

CONDITION = re.compile(r"^(quiet|busy(\d+))(?:_lp(\d+))?$")


class StressError(ValueError):
    pass


def parse_condition(name: str) -> dict:
    match = CONDITION.match(name)
    if not match:
        raise StressError(f"unknown condition {name!r}: give quiet or busyN, each optionally "
                          "followed by _lpM (for example quiet,busy4,busy4_lp2)")
    return {"name": name, "busy": int(match.group(2) or 0),
            "lp_threads": None if match.group(3) is None else int(match.group(3))}


@contextlib.contextmanager
def load(busy: int, lp_threads: int | None, digest_every: int = 1):
    """`busy` spinning processes (they die with this one), LP_NUM_THREADS=lp_threads for the
    evaluation's workers (None: the project's pin, jaxkart.determinism), and their episodes'
    digests marked every `digest_every` steps, for the duration of the block."""
    from jaxkart.workers import set_parent_death_signal

    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                                 preexec_fn=set_parent_death_signal) for _ in range(busy)]
    settings = {"JAXKART_DIGEST_EVERY": str(digest_every)} | (
        {} if lp_threads is None else {"LP_NUM_THREADS": str(lp_threads)})
    before = {k: os.environ.get(k) for k in settings}
    os.environ.update(settings)
    try:
        yield
    finally:
        for p in spinners:
            p.kill()
        for p in spinners:
            p.wait()
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def plan(conditions: list[str], repeats: int) -> list[tuple[dict, str]]:
    """[(condition, directory name)]: the reference once, then the others' repeats interleaved."""
    parsed = [parse_condition(c) for c in conditions]
    if len({c["name"] for c in parsed}) != len(parsed):
        raise StressError("each condition once, please: " + ",".join(conditions))
    out = [(parsed[0], f"{parsed[0]['name']}_0")]
    for i in range(repeats):
        out += [(c, f"{c['name']}_{i}") for c in parsed[1:]]
    return out


COUNTS = ("laps", "frames_differ", "state_differs", "actions_differ", "steps_differ",
          "other_field_differs")


def compare_to_reference(reference: Path, other: Path) -> dict:
    """Counts and the differing runs of `other` against `reference`."""
    a, b = read_records(reference), read_records(other)
    rows = {k: 0 for k in COUNTS} | {"differing": []}
    for key in sorted(a.keys() & b.keys()):
        x, y = a[key], b[key]
        rows["laps"] += 1
        dx, dy = x.get("digests") or {}, y.get("digests") or {}
        differ = {k: dx.get(k) != dy.get(k) for k in STREAMS}
        rows["frames_differ"] += differ["frames"]
        rows["state_differs"] += differ["state"]
        rows["actions_differ"] += differ["actions"]
        rows["steps_differ"] += x["steps"] != y["steps"]
        other_field = comparable(x, y) != comparable(y, x) and not any(differ.values())
        rows["other_field_differs"] += other_field
        if any(differ.values()) or other_field:
            rows["differing"].append({
                "run": key, "steps": [x["steps"], y["steps"]],
                "finish_time": [x.get("finish_time"), y.get("finish_time")],
                **{f"{k}_part_at": parting_step(x, y, k) for k in STREAMS},
                "worker_race": [(r.get("worker") or {}).get("race") for r in (x, y)]})
    return rows


def markdown(summary: dict) -> str:
    lines = [f"# Laps under load against `{summary['reference']}`", "",
             f"Controllers: {', '.join(summary['controllers'])}; {summary['runs']} runs each "
             f"and the unperturbed lap, {summary['workers']} workers; machine "
             f"{summary['machine']}.", "",
             "| condition | plays | laps | frames differ | state differs | actions differ "
             "| steps differ |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, row in summary["conditions"].items():
        lines.append(f"| {name} | {row['plays']} | {row['laps']} | {row['frames_differ']} | "
                     f"{row['state_differs']} | {row['actions_differ']} | "
                     f"{row['steps_differ']} |")
    lines += ["", f"Differing laps (the reference's, then this play's; the step at which each "
              f"stream first parted, to within {summary['digest_every']} steps: a frame s, the "
              f"state observed at step s, the action of step s - 1; each play's worker race):",
              ""]
    any_differ = False
    for row in summary["conditions"].values():
        for play, runs in row["differing"].items():
            for d in runs:
                any_differ = True
                lines.append(f"- {play}: {d['run']}: steps {d['steps'][0]} / {d['steps'][1]}; "
                             f"frames part at {d['frames_part_at']}, state at "
                             f"{d['state_part_at']}, actions at {d['actions_part_at']}; "
                             f"worker races {d['worker_race'][0]} / {d['worker_race'][1]}")
    if not any_differ:
        lines.append("- none")
    return "\n".join(lines) + "\n"


def run(controllers: list[str], out: Path, *, conditions: list[str], repeats: int, runs: int,
        workers: int, track: str = "lighthouse", digest_every: int = 1,
        quiet: bool = False) -> dict:
    from jaxkart import determinism
    from jaxkart import evaluate as ev

    if repeats < 1 or runs < 1 or workers < 1 or digest_every < 1:
        raise StressError("--repeats, --runs, --workers and --digest_every must be at least 1")
    plays = plan(conditions, repeats)
    out.mkdir(parents=True, exist_ok=True)
    expected = len(controllers) * (runs + 1)
    for condition, name in plays:
        directory = out / name
        done = len(fileio.finished_files(directory / "runs", "*.json"))
        if done >= expected:
            continue
        if not quiet:
            threads = condition["lp_threads"]
            print(f"stress: {name} ({condition['busy']} busy processes"
                  f"{'' if threads is None else f', LP_NUM_THREADS={threads}'})", flush=True)
        with load(condition["busy"], condition["lp_threads"], digest_every):
            ev.evaluate(controllers, directory, runs=runs, track=track, workers=workers,
                        quiet=quiet)
    reference = out / plays[0][1]
    summary = {"reference": plays[0][1], "controllers": controllers, "runs": runs,
               "workers": workers, "digest_every": digest_every,
               "machine": determinism.machine()["id"], "conditions": {}}
    for condition, name in plays[1:]:
        rows = compare_to_reference(reference, out / name)
        row = summary["conditions"].setdefault(
            condition["name"], {"plays": 0} | {k: 0 for k in COUNTS} | {"differing": {}})
        row["plays"] += 1
        for k in COUNTS:
            row[k] += rows[k]
        if rows["differing"]:
            row["differing"][name] = rows["differing"]
    fileio.write_json(out / "stress.json", summary)
    (out / "stress.md").write_text(markdown(summary))
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controller", action="append", required=True,
                        help="a controller as evaluate.py takes it (repeatable)")
    parser.add_argument("--conditions", default="quiet,busy4,busy4_lp2")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--track", default="lighthouse")
    parser.add_argument("--digest_every", type=int, default=1,
                        help="mark the episodes' digests every this many steps (1: find the "
                             "exact step at which two plays part)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    from jaxkart.evaluation.protocol import EvaluationError

    try:
        summary = run(args.controller, Path(args.out), conditions=args.conditions.split(","),
                      repeats=args.repeats, runs=args.runs, workers=args.workers,
                      track=args.track, digest_every=args.digest_every)
    except (StressError, EvaluationError) as e:
        print(f"stress: error: {e}", file=sys.stderr)
        return 2
    print((Path(args.out) / "stress.md").read_text())
    return 0 if all(r["frames_differ"] == r["state_differs"] == r["actions_differ"] == 0
                    for r in summary["conditions"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
