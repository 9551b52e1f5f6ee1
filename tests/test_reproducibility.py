"""Rerunning an evaluation reproduces every run, a learned driver's included (frames depend on
the race seed and the actions alone: jaxkart/game_clock.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxkart import determinism
from jaxkart import evaluate as ev
from jaxkart.evaluation import compare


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
        assert compare.comparable(first[key]) == compare.comparable(second[key]), key
        # every frame was the same: the digests are compared, and the lap was rendered
        assert first[key]["digests"]["frames"] and first[key]["digests"]["actions_at"], key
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


@pytest.mark.game
def test_the_stress_harness_plays_under_load_and_finds_a_changed_lap(tmp_path, capsys):
    from jaxkart.evaluation import stress

    out = tmp_path / "stress"
    summary = stress.run(["coach"], out, conditions=["quiet", "busy1_lp2"], repeats=2, runs=1,
                         workers=2, quiet=True)
    row = summary["conditions"]["busy1_lp2"]
    # two loaded plays of (1 run + the unperturbed lap), each lap the quiet one exactly
    assert row["plays"] == 2 and row["laps"] == 4
    assert row["frames_differ"] == row["state_differs"] == row["actions_differ"] == 0
    assert row["steps_differ"] == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "busy1_lp2_0", "busy1_lp2_1", "quiet_0", "stress.json", "stress.md"]
    # the spinners are gone and LP_NUM_THREADS is as it was
    assert "LP_NUM_THREADS" not in __import__("os").environ
    # A lap that did something else is found, with the step by which it parted; a rerun plays
    # nothing (every play is complete) and only compares.
    changed = out / "busy1_lp2_1" / "runs" / "coach" / "run_0000.json"
    record = json.loads(changed.read_text())
    # marked every step: the actions part at step 100
    assert len(record["digests"]["actions_at"]) == record["steps"]
    record["digests"]["actions_at"][99:] = ["0" * 12] * (record["steps"] - 99)
    record["digests"]["actions"] = "0" * 64
    changed.write_text(json.dumps(record))
    before = changed.stat().st_mtime_ns
    again = stress.run(["coach"], out, conditions=["quiet", "busy1_lp2"], repeats=2, runs=1,
                       workers=2, quiet=True)["conditions"]["busy1_lp2"]
    assert changed.stat().st_mtime_ns == before
    assert again["actions_differ"] == 1 and again["frames_differ"] == again["state_differs"] == 0
    [differing] = again["differing"]["busy1_lp2_1"]
    assert differing["run"] == "coach/run_0000.json" and differing["actions_part_at"] == 100
    assert differing["frames_part_at"] is None and differing["state_part_at"] is None
    assert "coach/run_0000.json" in (out / "stress.md").read_text()
    with pytest.raises(stress.StressError, match="quiet or busyN"):
        stress.run(["coach"], out, conditions=["quiet", "loud"], repeats=1, runs=1, workers=1)


_TRACE_RECORDS = """
import json, sys
from jaxkart.evaluation import trace
out = {}
for perturbed in (True, False):
    record, _ = trace.trace(sys.argv[1], track="lighthouse", seed=1235, steps=70,
                            perturbed=perturbed)
    out[str(perturbed)] = record
print(json.dumps(out))
"""


@pytest.mark.game
def test_trace_replays_a_protocol_run_with_its_perturbation_and_writes_its_frames(
        dt_workdir, tmp_path):
    # Each play in its own process: a process runs the game in one mode (rendered or not).
    import subprocess
    import sys

    import imageio.v3 as iio

    from jaxkart.evaluation.protocol import perturbation

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "jaxkart.evaluation.trace", *args],
                              capture_output=True, text=True, timeout=600)

    tiny = f"tiny=dt:{dt_workdir}#target=300"
    frames = tmp_path / "frames"
    done = cli("--controller", tiny, "--run", "1", "--steps", "70", "--from", "50", "--every",
               "10", "--frames", str(frames))
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith(f"{tiny} on lighthouse, run 1 (seed 1235, perturbed): 70 steps")
    assert [int(x.split()[0]) for x in lines[2:]] == [50, 60]
    written = sorted(p.name for p in frames.iterdir())
    assert written == ["sheet.png", "step_00050.png", "step_00060.png"]
    first, second = (iio.imread(frames / name) for name in written[1:])
    assert first.shape == (96, 128, 3) and (first != second).any()
    # the contact sheet holds them side by side, in order
    assert (iio.imread(frames / "sheet.png") == np.concatenate([first, second], 1)).all()
    # The run an evaluation plays as run 1 (seed 1235, its start perturbation), to the action
    # and the frame; and not the unperturbed lap of that seed.
    played = subprocess.run([sys.executable, "-c", _TRACE_RECORDS, tiny], capture_output=True,
                            text=True, timeout=600)
    assert played.returncode == 0, played.stderr
    records = json.loads(played.stdout.splitlines()[-1])
    perturbed, plain = records["True"], records["False"]
    assert perturbed["perturb_steps"] == len(perturbation(1235)) and not plain["perturb_steps"]
    ev.evaluate([tiny], tmp_path / "eval", runs=2, max_steps=70, workers=1, quiet=True)
    run = json.loads((tmp_path / "eval/runs/tiny/run_0001.json").read_text())
    assert perturbed["digests"]["actions"] == run["digests"]["actions"]
    assert perturbed["digests"]["frames"] == run["digests"]["frames"]
    assert plain["digests"]["actions"] != run["digests"]["actions"]
    # Frames already there are never overwritten; an unrendered controller has none to write.
    again = cli("--controller", tiny, "--run", "1", "--steps", "5", "--frames", str(frames))
    assert again.returncode == 2 and "is not empty" in again.stderr
    assert sorted(p.name for p in frames.iterdir()) == written
    (tmp_path / "a_file").write_text("kept")
    onto_file = cli("--controller", tiny, "--run", "1", "--steps", "5", "--frames",
                    str(tmp_path / "a_file"))
    assert onto_file.returncode == 2 and "is not empty" in onto_file.stderr
    assert (tmp_path / "a_file").read_text() == "kept"
    coach = cli("--controller", "coach", "--run", "0", "--steps", "5", "--frames",
                str(tmp_path / "coach"))
    assert coach.returncode == 2 and "is not rendered" in coach.stderr
    assert not (tmp_path / "coach").exists()


@pytest.mark.game
def test_trace_prints_a_controllers_steps_as_its_evaluation_plays_them(tmp_path, capsys):
    from jaxkart.evaluation import trace

    assert trace.main(["--controller", "coach_drift", "--seed", "1234", "--steps", "60",
                       "--every", "10"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("coach_drift on lighthouse, seed 1234: 60 steps")
    assert [int(x.split()[0]) for x in lines[2:]] == [0, 10, 20, 30, 40, 50]
    # the same episode as an evaluation's unperturbed lap of that seed, to the action
    record, _ = trace.trace("coach_drift", track="lighthouse", seed=1234, steps=60)
    ev.evaluate(["coach_drift"], tmp_path / "eval", runs=1, max_steps=60, workers=1, quiet=True)
    lap = json.loads((tmp_path / "eval/runs/coach_drift/unperturbed.json").read_text())
    assert record["digests"]["actions"] == lap["digests"]["actions"]
    assert trace.main(["--controller", "nope:x", "--steps", "5"]) == 2
    assert "trace: error:" in capsys.readouterr().err
