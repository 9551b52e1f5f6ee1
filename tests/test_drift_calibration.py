"""scripts/drift_calibration.py on a tiny trained DT: the coach's drift share of its validation
episodes, the DT's drift share per threshold, and one-line errors."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "drift_calibration.py"


def calibration(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_drift_calibration_report(dt_workdir, tmp_path):
    from jaxkart import checkpoints, episode_store, input_pipeline

    out = tmp_path / "calibration.md"
    run = calibration(dt_workdir, "--which", "latest", "--out", out)
    assert run.returncode == 0, run.stderr[-3000:]
    text = out.read_text()
    assert text.strip() in run.stdout
    # The coach's share: every validation step's drift flag (the synthetic episodes all have
    # meta drift=True, so there is no drift-off section).
    config, _ = checkpoints.load_for_inference(dt_workdir, "latest")
    _, val = input_pipeline.episode_splits(config)
    flags = np.concatenate([episode_store.open_memmap(e.path / "actions.npy")[:, 2]
                            for e in val])
    share = float(re.search(r"the coach drifted in ([0-9.]+) of them", text).group(1))
    assert share == pytest.approx(flags.mean(), abs=1e-4) and 0 < share < 1
    assert f"Coach with drift on: {len(flags)} steps" in text
    assert "Coach with drift off" not in text
    # The DT's share falls as the threshold rises, from all steps to none at the extremes.
    rows = [line.split("|")[1:-1] for line in text.splitlines()
            if re.match(r"\| -?[0-9.]+ \| [0-9.]+ \|", line)]
    thresholds = [float(r[0]) for r in rows]
    shares = [float(r[1]) for r in rows]
    assert thresholds == sorted(thresholds) and len(rows) >= 6
    assert all(a >= b for a, b in zip(shares, shares[1:], strict=False))
    assert "match: the DT drifts as often as the coach" in text
    assert "first drift (drift on)" in text


def test_drift_calibration_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    run = calibration(tmp_path / "empty")
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "no best checkpoint" in lines[0], run.stderr
