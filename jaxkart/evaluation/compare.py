"""Two evaluations of the same controllers, run by run: which laps a rerun played again exactly.

    python -m jaxkart.evaluation.compare runs/closed_loop/eval runs/closed_loop/eval_rerun

Every field of each run record is compared but the timings and the machine's id; a run that
only one directory holds is listed as missing. Exit status 0 when every run both hold is
identical, 1 otherwise.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

IGNORED = ("wall_s", "steps_per_s", "actor_s", "env_s", "machine", "video")


def _records(out: Path) -> dict[str, dict]:
    runs = out / "runs"
    if not runs.is_dir():
        raise SystemExit(f"error: {out} holds no runs/ directory: give an evaluation's --out")
    return {p.relative_to(runs).as_posix(): json.loads(p.read_text())
            for p in sorted(runs.rglob("*.json"))}


def compare(first: Path, second: Path) -> dict[str, dict]:
    """{controller: {"same": n, "different": [run files], "missing": [run files]}}."""
    a, b = _records(first), _records(second)
    out: dict[str, dict] = {}
    for key in sorted(a.keys() | b.keys()):
        row = out.setdefault(key.split("/")[0], {"same": 0, "different": [], "missing": []})
        if key not in a or key not in b:
            row["missing"].append(key)
            continue
        x = {k: v for k, v in a[key].items() if k not in IGNORED}
        y = {k: v for k, v in b[key].items() if k not in IGNORED}
        if x == y:
            row["same"] += 1
        else:
            fields = sorted(k for k in x.keys() | y.keys() if x.get(k) != y.get(k))
            row["different"].append(f"{key} ({', '.join(fields)})")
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
