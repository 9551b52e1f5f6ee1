"""scripts/plot_controllers.py: a figure of chosen controllers from an evaluation's summary."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from jaxkart.evaluation import protocol as proto
from jaxkart.evaluation import report

ROOT = Path(__file__).resolve().parent.parent


def plot(*args):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "plot_controllers.py"),
                           *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_plot_controllers(tmp_path):
    records = [{"controller": name, "kind": kind, "run": r, "seed": 1234 + r, "steps": steps + r,
                "return": 0.0, "finished": True, "rescues": 0, "perturbed": True}
               for name, kind, steps in (("coach", "coach", 609), ("dt", "dt", 601),
                                         ("other", "dt", 700)) for r in range(3)]
    unperturbed = [dict(r, run=proto.UNPERTURBED) for r in records if r["run"] == 0]
    report.write_results(tmp_path, records, unperturbed, proto.Protocol(), runs=3)
    out = tmp_path / "key.png"
    run = plot(tmp_path / "summary.json", "--controllers", "dt,coach", "--out", out)
    assert run.returncode == 0, run.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # an unknown controller or a file that is not a summary: one line, exit 2, nothing written
    for args, needle in (((tmp_path / "summary.json", "--controllers", "dt,nope"), "nope"),
                         ((tmp_path / "results.md", "--controllers", "dt"), "summary.json")):
        bad = tmp_path / "bad.png"
        run = plot(*args, "--out", bad)
        assert run.returncode == 2 and not bad.exists()
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], run.stderr
