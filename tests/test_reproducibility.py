"""Rerunning an evaluation reproduces every run, a learned driver's included (frames depend on
the race seed and the actions alone: jaxkart/game_clock.py)."""

from __future__ import annotations

import json

import pytest

from jaxkart import evaluate as ev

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
    assert len(first) == 2 and first.keys() == second.keys()
    for key in first:
        a = {k: v for k, v in first[key].items() if k not in TIMING}
        b = {k: v for k, v in second[key].items() if k not in TIMING}
        assert a == b, key
    # Its perturbed and unperturbed runs differ (the driving depends on what it does and
    # sees), so the comparison above can fail.
    assert first["runs/tiny/run_0000.json"]["return"] != first["runs/tiny/unperturbed.json"][
        "return"]
