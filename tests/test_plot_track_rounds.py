"""scripts/plot_track_rounds.py: a model's rounds per track, from per-track evaluations."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run(*args):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "plot_track_rounds.py"),
                           *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def _evals(root: Path, rows: dict[str, dict[str, tuple[float, float]]]) -> Path:
    for track, table in rows.items():
        (root / track).mkdir(parents=True)
        (root / track / "summary.json").write_text(json.dumps({
            "protocol": {"track": track, "max_steps": 1000, "base_seed": 9000},
            "table": [{"controller": name, "runs": 10, "steps": {"median": median},
                       "finish_rate": rate} for name, (median, rate) in table.items()]}))
    return root


def test_plot_track_rounds_reads_each_rounds_row_against_the_ai(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    import plot_track_rounds

    one = _evals(tmp_path / "a", {"x": {"ai": (800, 1.0), "m0": (1000, 0.0)},
                                  "y": {"ai": (500, 1.0), "m0": (450, 1.0)}})
    two = _evals(tmp_path / "b", {"x": {"ai": (800, 1.0), "m1": (720, 0.9)},
                                  "y": {"ai": (500, 1.0), "m1": (440, 1.0)}})
    series = plot_track_rounds.read_series([f"r0={one}:m0", f"r1={two}:m1"], ["x", "y"])
    assert [label for label, _ in series] == ["r0", "r1"]
    assert series[1][1]["x"] == {"finish_rate": 0.9, "vs_ai": 0.9}
    assert series[0][1]["y"]["vs_ai"] == 0.9 and series[0][1]["x"]["finish_rate"] == 0.0
    out = tmp_path / "rounds.png"
    run = _run("--series", f"r0={one}:m0", "--series", f"r1={two}:m1", "--tracks", "x,y",
               "--out", out)
    assert run.returncode == 0, run.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a missing row, track or malformed series: one line, exit 2, nothing written
    for spec, needle in ((f"r0={one}:m1", "no m1 row"), (f"r0={tmp_path}:m0", "summary.json"),
                         ("r0", "LABEL=EVALS_DIR:CONTROLLER")):
        bad = tmp_path / "bad.png"
        run = _run("--series", spec, "--tracks", "x,y", "--out", bad)
        lines = run.stderr.strip().splitlines()
        assert run.returncode == 2 and not bad.exists() and len(lines) == 1, run.stderr
        assert needle in lines[0], run.stderr
