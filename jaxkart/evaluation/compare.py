"""Two evaluations of the same controllers, run by run: which laps a rerun played again exactly.

    python -m jaxkart.evaluation.compare runs/closed_loop/eval runs/closed_loop/eval_rerun

Every field of each run record is compared but the timings, the machine's id and the worker
(the episode's digests too: every frame it saw and everything it did), and where two plays of
a lap differ, the step by which they parted; a run that only one directory holds is listed as
missing. Exit status 0 when every run both hold is identical, 1 otherwise.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from jaxkart import fileio
from jaxkart.rollout import EpisodeDigest

# What a rerun may change: the timings, the machine's id, the video's path, the worker.
IGNORED = ("wall_s", "steps_per_s", "actor_s", "env_s", "machine", "video", "worker")
STREAMS = EpisodeDigest.STREAMS  # the episode's digests


def comparable(record: dict, other: dict | None = None) -> dict:
    """`record` without the fields a rerun may change. Against `other`: without its digests
    if `other` has none (records written before session 11), and without their marks if the
    two were marked at different intervals."""
    out = {k: v for k, v in record.items() if k not in IGNORED}
    if other is not None and "digests" in out:
        if "digests" not in other:
            del out["digests"]
        elif other["digests"].get("every") != out["digests"].get("every"):
            out["digests"] = {k: out["digests"][k] for k in STREAMS}
    return out


def parting_step(a: dict, b: dict, stream: str = "frames") -> int | None:
    """The step by which two plays' `stream` digests first differ: a mark's step (so the exact
    step when they were marked every step), or the end; None if they never differ, or if
    either record lacks the marks or the two were marked at different intervals."""
    x, y = a.get("digests") or {}, b.get("digests") or {}
    every = x.get("every")
    marks_x, marks_y = x.get(f"{stream}_at"), y.get(f"{stream}_at")
    if not marks_x or not marks_y or every != y.get("every"):
        return None
    for i, (u, v) in enumerate(zip(marks_x, marks_y, strict=False)):
        if u != v:
            return min((i + 1) * every, a["steps"], b["steps"])
    if len(marks_x) != len(marks_y) or x.get(stream) != y.get(stream):
        return min(a["steps"], b["steps"])
    return None


def read_records(out: Path) -> dict[str, dict]:
    runs = out / "runs"
    if not runs.is_dir():
        raise SystemExit(f"error: {out} holds no runs/ directory: give an evaluation's --out")
    return {p.relative_to(runs).as_posix(): json.loads(p.read_text())
            for p in fileio.finished_files(runs, "*.json")}


def compare(first: Path, second: Path) -> dict[str, dict]:
    """{controller: {"same": n, "different": [run files], "missing": [run files]}}."""
    a, b = read_records(first), read_records(second)
    out: dict[str, dict] = {}
    for key in sorted(a.keys() | b.keys()):
        row = out.setdefault(key.split("/")[0], {"same": 0, "different": [], "missing": []})
        if key not in a or key not in b:
            row["missing"].append(key)
            continue
        x, y = comparable(a[key], b[key]), comparable(b[key], a[key])
        if x == y:
            row["same"] += 1
        else:
            fields = sorted(k for k in x.keys() | y.keys() if x.get(k) != y.get(k))
            where = [f"{name} part by step {step}" for name in STREAMS
                     if (step := parting_step(a[key], b[key], name)) is not None]
            row["different"].append(f"{key} ({', '.join(fields)})"
                                    + (f" [{'; '.join(where)}]" if where else ""))
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: python -m jaxkart.evaluation.compare EVAL_DIR OTHER_EVAL_DIR",
              file=sys.stderr)
        return 2
    result = compare(Path(argv[0]), Path(argv[1]))
    same = sum(r["same"] for r in result.values())
    different = sum(len(r["different"]) for r in result.values())
    for name, row in result.items():
        print(f"{name}: {row['same']} identical, {len(row['different'])} different, "
              f"{len(row['missing'])} in one directory only")
        for line in row["different"]:
            print(f"  differs: {line}")
    print(f"all: {same} identical, {different} different")
    return 0 if different == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
