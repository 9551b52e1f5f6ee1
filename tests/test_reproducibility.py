"""Rerunning an evaluation reproduces every run, a learned driver's included (frames depend on
the race seed and the actions alone: jaxkart/game_clock.py)."""

from __future__ import annotations

import json

import pytest

from jaxkart import determinism
from jaxkart import evaluate as ev
from jaxkart.evaluation import compare

TIMING = ("wall_s", "steps_per_s", "actor_s", "env_s")


@pytest.mark.game
def test_a_dt_evaluation_rerun_reproduces_every_run(dt_workdir, tmp_path):
    # The tiny DT steers from its frames, so a frame that differed would change its laps.
    records = []
    for name in ("first", "second"):
        out = tmp_path / name
        ev.evaluate([f"tiny=dt:{dt_workdir}#target=300"], out, runs=1, max_steps=70,
                    workers=2, quiet=True)
        records.append({p.relative_to(out).as_posix(): json.loads(p.read_text())
                        for p in sorted((out / "runs").rglob("*.json"))})
    first, second = records
    # Both recorded this machine, and the report says the runs come from it alone.
    assert {r["machine"] for r in first.values()} == {determinism.machine()["id"]}
    assert "Every run was played on machine" in (tmp_path / "second" / "results.md").read_text()
    assert len(first) == 2 and first.keys() == second.keys()
    for key in first:
        a = {k: v for k, v in first[key].items() if k not in TIMING}
        b = {k: v for k, v in second[key].items() if k not in TIMING}
        assert a == b, key
    # Its perturbed and unperturbed runs differ (the driving depends on what it does and
    # sees), so the comparison above can fail.
    assert first["runs/tiny/run_0000.json"]["return"] != first["runs/tiny/unperturbed.json"][
        "return"]
    # The comparison tool agrees, and sees a changed lap.
    same = compare.compare(tmp_path / "first", tmp_path / "second")
    assert same["tiny"]["same"] == 2 and not same["tiny"]["different"]
    changed = tmp_path / "second" / "runs" / "tiny" / "run_0000.json"
    changed.write_text(json.dumps(dict(json.loads(changed.read_text()), steps=1)))
    assert compare.main([str(tmp_path / "first"), str(tmp_path / "second")]) == 1
    assert compare.compare(tmp_path / "first", tmp_path / "second")["tiny"]["different"] == [
        "tiny/run_0000.json (steps)"]
