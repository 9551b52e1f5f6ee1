"""Evaluation: statistics against plain Python, controller parsing, the perturbation, and
`evaluate.py` end to end against the real game (tables, plots, resumption, errors, a DT)."""

from __future__ import annotations

import csv
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxkart.evaluation import checks, compare, episodes, report
from jaxkart.evaluation.protocol import (
    UNPERTURBED,
    EvaluationError,
    Protocol,
    parse_controller,
    parse_controllers,
    perturbation,
)

ROOT = Path(__file__).resolve().parents[1]


def evaluate_py(*args, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
    return subprocess.run([sys.executable, str(ROOT / "evaluate.py"), *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


def file_states(directory: Path) -> dict:
    """{relative path: (inode, mtime_ns)} of every file under `directory`."""
    return {str(p.relative_to(directory)): (p.stat().st_ino, p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*")) if p.is_file()}


def assert_one_line_error(run, *needles):
    assert run.returncode != 0
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("evaluate.py: error:"), run.stderr[-2000:]
    for needle in needles:
        assert needle in lines[0], lines[0]


def table_rows(markdown: str, heading: str) -> list[list[str]]:
    """The body rows of the Markdown table under `heading` (cells stripped)."""
    lines = markdown.split(heading, 1)[1].splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("|"))
    rows = []
    for line in lines[first + 2:]:  # after the header and the --- line
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


# --- no game ------------------------------------------------------------------------------------

def _record(controller, run, steps, ret, finished, rescues):
    return {"controller": controller, "kind": "coach", "run": run, "seed": 1234 + run,
            "steps": steps, "return": ret, "finished": finished, "rescues": rescues,
            "perturbed": True}


def test_summary_statistics_match_plain_python(tmp_path):
    rng = np.random.default_rng(0)
    records, expected = [], {}
    for name, n in (("fast", 7), ("slow", 4), ("one", 1)):
        steps = [int(s) for s in rng.integers(580, 700, n)]
        returns = [float(r) for r in rng.normal(250, 20, n)]
        finished = [bool(f) for f in rng.random(n) < 0.7]
        rescues = [int(r) for r in rng.integers(0, 3, n)]
        records += [_record(name, i, *values)
                    for i, values in enumerate(zip(steps, returns, finished, rescues, strict=True))]
        expected[name] = (steps, returns, finished, rescues)
    rng.shuffle(records)  # rows come in order of first appearance, runs in any order

    rows = report.summarize(records)
    assert sorted(row["controller"] for row in rows) == ["fast", "one", "slow"]
    for row in rows:
        steps, returns, finished, rescues = expected[row["controller"]]
        assert row["runs"] == len(steps)
        for key, values in (("steps", steps), ("return", returns)):
            stats = row[key]
            assert stats["mean"] == pytest.approx(statistics.mean(values))
            assert stats["median"] == pytest.approx(statistics.median(values))
            assert stats["std"] == pytest.approx(statistics.pstdev(values))  # population std
            assert stats["max"] == max(values) and stats["min"] == min(values)
            assert stats["range"] == pytest.approx(max(values) - min(values))
        assert row["finish_rate"] == pytest.approx(sum(finished) / len(finished))
        assert row["mean_rescues"] == pytest.approx(sum(rescues) / len(rescues))

    # The files: one row per controller in each table, plots non-empty PNGs.
    protocol = Protocol()
    unperturbed = [dict(_record(name, 0, 600, 280.0, True, 0), run=UNPERTURBED)
                   for name in ("fast", "slow", "one")]
    summary = report.write_results(tmp_path, records, unperturbed, protocol, runs=7)
    markdown = (tmp_path / "results.md").read_text()
    for heading in ("## Steps", "## Returns", "## Unperturbed lap"):
        assert sorted(r[0] for r in table_rows(markdown, heading)) == ["fast", "one", "slow"]
    fast = [r for r in table_rows(markdown, "## Steps") if r[0] == "fast"][0]
    assert float(fast[3]) == statistics.median(expected["fast"][0])
    for png in ("median_steps.png", "median_return.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(tmp_path / "runs.csv") as f:
        assert len(list(csv.DictReader(f))) == len(records) + 3
    assert json.loads((tmp_path / "summary.json").read_text())["table"] == summary["table"]


def test_parse_controllers():
    specs = parse_controllers("coach,coach_drift,ai,dt:runs/full,mine=dt:runs/full@latest")
    assert [s.name for s in specs] == ["coach", "coach_drift", "ai", "dt:full", "mine"]
    assert [s.kind for s in specs] == ["coach", "coach_drift", "ai", "dt", "dt"]
    assert specs[3].which == "best" and specs[4].which == "latest"
    assert specs[3].workdir == "runs/full"  # relative to the repository: results name no machine
    assert [s.render for s in specs] == [False, False, False, True, True]
    assert parse_controller("dt:runs/full@latest").name == "dt:full@latest"
    with pytest.raises(EvaluationError, match="unknown controller 'coachh'"):
        parse_controllers(["coachh"])
    with pytest.raises(EvaluationError, match="@best or @latest"):
        parse_controllers(["dt:runs/full@newest"])
    with pytest.raises(EvaluationError, match="both named"):
        parse_controllers(["dt:a/full", "dt:b/full"])
    # A DT's own target return: in its default name, its description and its runs.
    own, named, plain = parse_controllers("dt:runs/full#target=300,hi=dt:runs/full@latest"
                                             "#target=1e3,dt:runs/full@latest")
    assert (own.name, own.which, own.target_return) == ("dt:full#target=300", "best", 300.0)
    assert (named.name, named.which, named.target_return) == ("hi", "latest", 1000.0)
    assert own.workdir == plain.workdir and plain.target_return is None
    assert own.describe()["target_return"] == 300.0 and "target_return" not in plain.describe()
    protocol = Protocol(target_return=500.0)
    assert [s.effective_target_return(protocol) for s in (own, named, plain)] == [300, 1000, 500]
    # ... and its drift threshold, alone or with a target, in either order.
    low, both, swapped = parse_controllers(
        "dt:runs/full#drift_threshold=-1.5,b=dt:runs/full#target=300#drift_threshold=-1,"
        "c=dt:runs/full@latest#drift_threshold=-1#target=300")
    assert (low.name, low.drift_threshold, low.target_return) == (
        "dt:full#drift_threshold=-1.5", -1.5, None)
    assert (both.target_return, both.drift_threshold) == (300.0, -1.0)
    assert (swapped.which, swapped.target_return, swapped.drift_threshold) == ("latest", 300, -1)
    assert both.describe()["drift_threshold"] == -1.0 and "drift_threshold" not in own.describe()
    # A target per metre of lap, for a model of many tracks (evaluate resolves it per track).
    per = parse_controller("dt:runs/full#target_per_metre=0.33")
    assert (per.name, per.target_per_metre, per.target_return) == (
        "dt:full#target_per_metre=0.33", 0.33, None)
    assert per.describe()["target_per_metre"] == 0.33
    # Sampled drift: its own name and identity; a plain spec does not name it.
    sampled = parse_controller("dt:runs/full#target=300#drift_sample=1")
    assert sampled.name == "dt:full#target=300#drift_sample=1" and sampled.drift_sample
    assert sampled.describe()["drift_sample"] is True and "drift_sample" not in own.describe()
    assert not parse_controller("dt:runs/full#drift_sample=0").drift_sample
    banded = parse_controller("dt:runs/full#drift_sample=1#drift_band=3")
    assert banded.drift_band == 3.0 and banded.describe()["drift_band"] == 3.0
    assert banded.name == "dt:full#drift_sample=1#drift_band=3"
    for bad in ("dt:runs/full#drift_band=3", "dt:runs/full#drift_sample=1#drift_band=0"):
        with pytest.raises(EvaluationError, match="drift_band=B needs"):
            parse_controller(bad)
    # The acceleration as a decision: its name and identity; a plain spec leaves the model's.
    decided = parse_controller("dt:runs/full#target=300#acceleration_threshold=0.5")
    assert decided.name == "dt:full#target=300#acceleration_threshold=0.5"
    assert decided.acceleration_threshold == 0.5
    assert decided.describe()["acceleration_threshold"] == 0.5
    assert own.acceleration_threshold is None and "acceleration_threshold" not in own.describe()
    for bad in ("dt:runs/full#acceleration_threshold=1", "dt:runs/full#acceleration_threshold=-0.1"):
        with pytest.raises(EvaluationError, match="acceleration_threshold=T needs 0 <= T < 1"):
            parse_controller(bad)
    # The drift macro: a hold and its cooldown, in the name and the identity.
    held = parse_controller("dt:runs/full#target=360#hold=16#cooldown=6")
    assert held.name == "dt:full#target=360#hold=16#cooldown=6"
    assert (held.hold_steps, held.cooldown_steps) == (16, 6)
    assert held.describe()["hold_steps"] == 16 and "hold_steps" not in own.describe()
    assert parse_controller("dt:runs/full#hold=12").cooldown_steps == 0
    for bad, message in (("dt:runs/full#drift_sample=2", "drift_sample is 1"),
                         ("dt:runs/full#hold=0", "hold >= 1"),
                         ("dt:runs/full#hold=2.5", "whole number"),
                         ("dt:runs/full#hold=4#cooldown=-1", "cooldown >= 0"),
                         ("dt:runs/full#cooldown=3", "needs #hold"),
                         ("planner:runs/p#hold=10", "dt: controllers only"),
                         ("dt:runs/full#target=300#target_per_metre=0.3", "not both"),
                         ("dt:runs/full#target=abc", "target=<a number>"),
                         ("dt:runs/full#speed=3", "target=<a number>"),
                         ("dt:runs/full#target=3#target=4", "each once"),
                         ("dt:runs/full#drift_threshold=nan", "drift_threshold=<a number>"),
                         ("planner:runs/p#target=300", "dt: controllers only"),
                         ("planner:runs/p#drift_threshold=-1", "dt: controllers only")):
        with pytest.raises(EvaluationError, match=message):
            parse_controller(bad)


def test_perturbation_depends_on_the_seed_only():
    a, b = perturbation(1234), perturbation(1234)
    np.testing.assert_array_equal(a, b)
    draws = [perturbation(1234 + r, 15) for r in range(50)]
    assert all(1 <= len(d) <= 15 and np.all(np.abs(d) <= 1) for d in draws)
    assert len({len(d) for d in draws}) > 5


def test_errors_without_the_game(tmp_path):
    out = tmp_path / "out"
    assert_one_line_error(evaluate_py("--controllers", "coach,bogus", "--out", out),
                          "unknown controller 'bogus'", "coach_drift")
    assert_one_line_error(evaluate_py("--controllers", "dt:" + str(tmp_path / "nowhere"),
                                      "--out", out), "no training workdir", "train.py")
    assert not out.exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("not an evaluation")
    assert_one_line_error(evaluate_py("--controllers", "coach", "--out", tmp_path / "mine"),
                          "refusing to write")
    assert os.listdir(tmp_path / "mine") == ["notes.txt"]


def test_plan_jobs_plays_only_what_is_missing(tmp_path):
    coach, dt = parse_controllers(["coach", "tiny=dt:runs/tiny"])
    protocol = Protocol()

    def planned():
        return [(j.controller.name, j.run, j.seed, j.perturb, j.render, j.record_path is not None,
                 j.video_path is not None)
                for j in episodes.plan_jobs(tmp_path, [coach, dt], protocol, 2, "gif")]

    # The coach's video is a rendered replay of run 0; the DT's comes from its rendered run 0.
    assert planned() == [("coach", 0, 1234, True, False, True, False),
                         ("coach", 0, 1234, True, True, False, True),
                         ("coach", 1, 1235, True, False, True, False),
                         ("coach", None, 1234, False, False, True, False),
                         ("tiny", 0, 1234, True, True, True, True),
                         ("tiny", 1, 1235, True, True, True, False),
                         ("tiny", None, 1234, False, True, True, False)]
    for spec in (coach, dt):
        for run in (0, 1, None):
            path = episodes.run_path(tmp_path, spec, run)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"steps": 600}))
        episodes.video_path(tmp_path, spec, "gif").parent.mkdir(exist_ok=True)
        episodes.video_path(tmp_path, spec, "gif").write_bytes(b"GIF89a")
    assert planned() == []
    episodes.run_path(tmp_path, dt, 1).write_text("{\"steps\": 6")  # unreadable: redone
    assert planned() == [("tiny", 1, 1235, True, True, True, False)]


# --- the real game --------------------------------------------------------------------------

@pytest.mark.game
def test_the_coach_with_the_drift_macro_holds_each_drift_16_steps(tmp_path):
    """coach_macro: the drift coach with the DTs' macro (controllers.DRIFT_MACRO), perturbed
    like every controller, its holds recorded."""
    from jaxkart.controllers import DRIFT_MACRO

    spec = parse_controller("coach_macro")
    assert (spec.kind, spec.hold_steps, spec.cooldown_steps, spec.render) == (
        "coach_macro", *DRIFT_MACRO, False)
    assert spec.describe()["hold_steps"] == DRIFT_MACRO[0]
    out = tmp_path / "eval"
    run = evaluate_py("--controllers", "coach_drift,coach_macro", "--runs", 1, "--max_steps",
                      300, "--out", out)
    assert run.returncode == 0, run.stderr[-3000:]
    for name in ("run_0000", "unperturbed"):
        held = json.loads((out / "runs" / "coach_macro" / f"{name}.json").read_text())
        plain = json.loads((out / "runs" / "coach_drift" / f"{name}.json").read_text())
        assert (held["hold_steps"], held["cooldown_steps"]) == DRIFT_MACRO
        assert held["drift_holds"] >= 2 and "drift_holds" not in plain
        hold = DRIFT_MACRO[0]
        assert hold * (held["drift_holds"] - 1) < held["drift_steps"] <= hold * held["drift_holds"]
        assert held["perturbed"] is (name == "run_0000")
        assert held["drift_steps"] > plain["drift_steps"]  # the heuristic lets go sooner


@pytest.mark.game
def test_short_evaluation_tables_plots_resumption(tmp_path):
    out = tmp_path / "eval"
    args = ["--controllers", "coach,coach_drift,ai", "--runs", 2, "--max_steps", 120,
            "--out", out]
    run = evaluate_py(*args)
    assert run.returncode == 0, run.stderr[-3000:]
    for name in ("results.md", "runs.csv", "summary.json", "evaluation.json"):
        assert (out / name).is_file()
    for png in ("median_steps.png", "median_return.png"):
        assert (out / png).stat().st_size > 1000
    markdown = (out / "results.md").read_text()
    assert markdown in run.stdout  # printed too
    for heading in ("## Steps", "## Returns", "## Unperturbed lap"):
        assert [r[0] for r in table_rows(markdown, heading)] == ["coach", "coach_drift", "ai"]
    assert "Start perturbation ON" in markdown

    def record(name, run):
        return json.loads((out / "runs" / name / f"{run}.json").read_text())

    coach = [record("coach", f"run_{r:04d}") for r in range(2)]
    unperturbed = record("coach", "unperturbed")
    assert all(r["steps"] == 120 and r["truncated"] for r in coach)  # the time limit
    # The deterministic coach drives different runs: the seeded start perturbation.
    assert coach[0]["return"] != coach[1]["return"]
    assert all(r["perturbed"] and r["perturb_steps"] >= 1 for r in coach)
    assert all(r["perturb_start"] >= 40 for r in coach)  # after the countdown
    assert not unperturbed["perturbed"] and unperturbed["perturb_steps"] == 0
    assert unperturbed["return"] not in (coach[0]["return"], coach[1]["return"])
    # ... the same perturbation for every controller that takes actions; none for the AI.
    drift = record("coach_drift", "run_0000")
    assert drift["perturb_steps"] == coach[0]["perturb_steps"] == len(perturbation(1234))
    assert record("ai", "run_0000")["perturb_steps"] == 0
    # Drift steps: the drift-off coach never drifts; the AI's actions are not seen.
    assert all(r["drift_steps"] == 0 for r in coach)
    assert isinstance(drift["drift_steps"], int) and record("ai", "run_0000")["drift_steps"] is None
    summary = json.loads((out / "summary.json").read_text())
    assert summary["protocol"]["perturb"] and summary["protocol"]["max_steps"] == 120
    assert [u["controller"] for u in summary["unperturbed"]] == ["coach", "coach_drift", "ai"]

    # Resumption: delete two runs; the rerun redoes exactly those, the rest untouched.
    ai_unperturbed = record("ai", "unperturbed")
    (out / "runs" / "coach" / "run_0001.json").unlink()
    (out / "runs" / "ai" / "unperturbed.json").unlink()
    runs_before = file_states(out / "runs")
    again = evaluate_py(*args)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "7 done, 2 to run" in again.stdout
    runs_after = file_states(out / "runs")
    assert set(runs_after) - set(runs_before) == {"coach/run_0001.json", "ai/unperturbed.json"}
    assert {k: runs_after[k] for k in runs_before} == runs_before
    # Redone runs are the same runs: the coach is deterministic, and every race (the AI's too)
    # depends on its seed alone, whatever races its worker ran before.
    for redone, original in ((record("coach", "run_0001"), coach[1]),
                             (record("ai", "unperturbed"), ai_unperturbed)):
        assert compare.comparable(redone) == compare.comparable(original)
        assert redone["digests"]["actions"] == original["digests"]["actions"]
    markdown = (out / "results.md").read_text()
    for heading in ("## Steps", "## Returns", "## Unperturbed lap"):  # each run counted once
        assert [r[0] for r in table_rows(markdown, heading)] == ["coach", "coach_drift", "ai"]
    # the coaches pair with each other over both runs; the unperturbable AI with nothing
    paired = table_rows(markdown, "## Paired with the coaches")
    assert [(r[0], r[1], r[2]) for r in paired] == [("coach_drift", "coach", "2"),
                                                    ("coach", "coach_drift", "2")]

    # A changed protocol is refused, nothing touched.
    everything = file_states(out)
    assert_one_line_error(evaluate_py(*args[:-4], "--max_steps", 100, "--out", out),
                          "different protocol", "max_steps: 120 -> 100")
    assert_one_line_error(evaluate_py(*args, "--no-perturb"), "perturb: True -> False")
    assert file_states(out) == everything

    # Without perturbation the deterministic coach drives the same lap every run.
    plain = tmp_path / "plain"
    run = evaluate_py("--controllers", "coach", "--runs", 2, "--max_steps", 120, "--no-perturb",
                      "--out", plain)
    assert run.returncode == 0, run.stderr[-3000:]
    a, b = (json.loads((plain / "runs" / "coach" / f"run_000{r}.json").read_text())
            for r in range(2))
    assert (a["steps"], a["return"]) == (b["steps"], b["return"])
    assert a["return"] == unperturbed["return"]
    assert not (plain / "runs" / "coach" / "unperturbed.json").exists()  # run 0 is that lap
    assert "Start perturbation OFF" in (plain / "results.md").read_text()


@pytest.mark.game
def test_unknown_track_lists_the_valid_ones(tmp_path):
    run = evaluate_py("--controllers", "coach", "--track", "lighthose", "--out", tmp_path / "o")
    assert_one_line_error(run, "unknown track 'lighthose'", "lighthouse")
    assert not (tmp_path / "o").exists()


# --- a Decision Transformer, end to end -----------------------------------------------------

@pytest.mark.game
@pytest.mark.slow
def test_decision_transformer_end_to_end(dt_workdir, tmp_path):
    out = tmp_path / "eval"
    # Two episodes each (run 0 and the unperturbed lap): rendered DT episodes are slow here.
    run = evaluate_py("--controllers", f"tiny=dt:{dt_workdir}@latest,coach,"
                      f"low=dt:{dt_workdir}@latest#target_per_metre=0.0227#drift_threshold=-1e9,"
                      f"held=dt:{dt_workdir}@latest#drift_threshold=-1e9#hold=3#cooldown=2",
                      "--runs", 1,
                      "--max_steps", 60, "--video", "--video_format", "gif", "--out", out)
    assert run.returncode == 0, run.stderr[-3000:]
    markdown = (out / "results.md").read_text()
    for heading in ("## Steps", "## Returns", "## Unperturbed lap"):
        assert [r[0] for r in table_rows(markdown, heading)] == ["tiny", "coach", "low", "held"]
    assert "Target returns other than the protocol's: low 20." in markdown
    low = json.loads((out / "runs" / "low" / "run_0000.json").read_text())
    # 0.0227 per metre of lighthouse's 880 m lap: a target of 20.0
    assert (low["target_return"], low["drift_threshold"]) == (20.0, -1e9)
    # a threshold no logit stays under: every step drifts but the perturbation's
    assert low["drift_steps"] == low["steps"] - low["perturb_steps"] > 0
    # The same DT with the drift macro: drifts of 3 steps, 2 without between them.
    held = json.loads((out / "runs" / "held" / "unperturbed.json").read_text())
    assert (held["hold_steps"], held["cooldown_steps"]) == (3, 2) and held["drift_holds"] >= 10
    assert 3 * (held["drift_holds"] - 1) < held["drift_steps"] <= 3 * held["drift_holds"]
    assert held["drift_steps"] < 0.7 * held["steps"]
    records = [json.loads((out / "runs" / "tiny" / f"{r}.json").read_text())
               for r in ("run_0000", "unperturbed")]
    assert all(r["rendered"] and r["steps"] == 60 and r["checkpoint_step"] == 1
               and r["target_return"] == 500.0 and r["drift_threshold"] == 0.0
               for r in records)
    perturbed, unperturbed = records
    # The time limit cuts the perturbation short: it starts after the ~50-step countdown.
    assert perturbed["perturb_steps"] == min(len(perturbation(1234)),
                                             60 - perturbed["perturb_start"])
    assert unperturbed["perturb_steps"] == 0 and perturbed["return"] != unperturbed["return"]
    controllers = json.loads((out / "evaluation.json").read_text())["controllers"]
    assert controllers["tiny"]["which"] == "latest" and controllers["coach"] == {"kind": "coach"}
    # One video each: the DT's from its rendered run 0, the coach's from a rendered replay.
    for name in ("tiny", "coach"):
        assert (out / "videos" / f"{name}.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    assert "video coach run 0" in run.stdout and "video tiny" not in run.stdout

    # Bad checkpoints: one line saying what to do.
    (tmp_path / "empty").mkdir()
    assert_one_line_error(evaluate_py("--controllers", f"dt:{tmp_path / 'empty'}", "--out",
                                      tmp_path / "o"), "no best checkpoint", "train.py")
    assert_one_line_error(evaluate_py("--controllers", f"dt:{dt_workdir}", "--max_steps", 5000,
                                      "--out", tmp_path / "o"), "max_timestep")
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_incompatible_checkpoints_are_refused(dt_workdir, monkeypatch):
    from jaxkart import checkpoints

    spec = parse_controller(f"dt:{dt_workdir}")
    checked = checks.check_dt(spec, Protocol())
    assert checked.checkpoint_step == 1 and checked.image_shape == (96, 128, 3)
    config, variables = checkpoints.load_for_inference(dt_workdir)

    wider = config.copy_and_resolve_references()
    wider.model.embed_dim = 48  # the variables are for 32
    monkeypatch.setattr(checkpoints, "load_for_inference", lambda *a: (wider, variables))
    with pytest.raises(EvaluationError, match="does not fit its model.*train.py"):
        checks.check_dt(spec, Protocol())
    autoencoder = config.copy_and_resolve_references()
    autoencoder.task = "autoencoder"
    monkeypatch.setattr(checkpoints, "load_for_inference", lambda *a: (autoencoder, variables))
    with pytest.raises(EvaluationError, match="not a Decision Transformer"):
        checks.check_dt(spec, Protocol())


def test_sign_test_matches_the_binomial_tail():
    assert report.sign_test_p(0, 0) == 1.0
    assert report.sign_test_p(5, 5) == 1.0
    assert report.sign_test_p(10, 2) == pytest.approx(2 * (1 + 12 + 66) / 4096)
    assert report.sign_test_p(2, 10) == report.sign_test_p(10, 2)
    assert report.sign_test_p(20, 0) == pytest.approx(2 / 2 ** 20)


def test_paired_compares_run_by_run_with_the_coaches(tmp_path):
    coach = [610, 608, 609, 607, 611]
    dt = [608, 608, 612, 600, 605]  # faster, tied, slower, faster, faster
    records = ([_record("coach", i, s, 0.0, True, 0) for i, s in enumerate(coach)]
               + [dict(_record("dt", i, s, 0.0, True, 0), kind="dt") for i, s in enumerate(dt)]
               # the AI is not perturbed: it pairs with nothing
               + [dict(_record("ai", i, 650, 0.0, True, 0), kind="ai", perturbed=False)
                  for i in range(5)])
    rows = report.paired(records)
    assert [(r["controller"], r["reference"]) for r in rows] == [("dt", "coach")]
    (row,) = rows
    diffs = [d - c for d, c in zip(dt, coach, strict=True)]
    assert (row["faster"], row["tied"], row["slower"], row["pairs"]) == (3, 1, 1, 5)
    assert row["median_difference"] == statistics.median(diffs)
    assert row["mean_difference"] == pytest.approx(statistics.mean(diffs))
    assert row["sign_test_p"] == pytest.approx(report.sign_test_p(3, 1))
    # a DT named "coach" is not a reference; without a coach there is no comparison
    renamed = [dict(r, kind="dt") if r["controller"] == "coach" else r for r in records]
    assert report.paired(renamed) == []
    unperturbed = [dict(_record(n, 0, 600, 280.0, True, 0), run=UNPERTURBED)
                   for n in ("coach", "dt", "ai")]
    summary = report.write_results(tmp_path, records, unperturbed, Protocol(), runs=5)
    assert summary["paired"] == rows
    table = table_rows((tmp_path / "results.md").read_text(), "## Paired with the coaches")
    assert table == [["dt", "coach", "5", "3", "1", "1", "-2", "-2.40",
                      f"{report.sign_test_p(3, 1):.3g}"]]
    # the coach with the drift macro is a reference too (the line a macro DT imitates)
    macro = [dict(_record("coach_macro", i, s - 10, 0.0, True, 0), kind="coach_macro")
             for i, s in enumerate(coach)]
    rows = report.paired(records + macro)
    assert [(r["controller"], r["reference"]) for r in rows] == [
        ("dt", "coach"), ("coach_macro", "coach"), ("coach", "coach_macro"), ("dt", "coach_macro")]
    assert (rows[-1]["faster"], rows[-1]["slower"]) == (0, 5)


def test_drift_share_counts_the_executed_drift_steps(tmp_path):
    records = ([dict(_record("coach_drift", i, s, 0.0, True, 0), drift_steps=d)
                for i, (s, d) in enumerate(((600, 60), (610, 0), (590, 118)))]
               # the AI's actions are not seen; a record from before the count has none
               + [dict(_record("ai", i, 650, 0.0, True, 0), kind="ai", drift_steps=None)
                  for i in range(2)]
               + [_record("old", 0, 600, 0.0, True, 0),
                  dict(_record("old", 1, 600, 0.0, True, 0), drift_steps=10)])
    rows = {row["controller"]: row for row in report.summarize(records)}
    assert rows["coach_drift"]["drift_share"] == pytest.approx(178 / 1800)
    assert rows["ai"]["drift_share"] is None and rows["old"]["drift_share"] is None
    unperturbed = [dict(_record(n, 0, 600, 0.0, True, 0), run=UNPERTURBED)
                   for n in ("coach_drift", "ai", "old")]
    report.write_results(tmp_path, records, unperturbed, Protocol(), runs=3)
    table = {r[0]: r for r in table_rows((tmp_path / "results.md").read_text(), "## Steps")}
    assert (table["coach_drift"][-1], table["ai"][-1], table["old"][-1]) == ("0.099", "-", "-")
    with open(tmp_path / "runs.csv") as f:
        assert [r["drift_steps"] for r in csv.DictReader(f)][:3] == ["60", "0", "118"]


@pytest.mark.game
def test_two_shards_in_parallel_fill_one_evaluation(tmp_path):
    """--shard 0/2 and 1/2, side by side in one directory, play each run once and end with the
    report an unsharded evaluation writes (the same runs, the same results.md)."""
    common = ["--controllers", "coach,coach_drift", "--runs", "2", "--max_steps", "70",
              "--workers", "1"]
    assert evaluate_py(*common, "--out", tmp_path / "whole").returncode == 0
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, str(ROOT / "evaluate.py"), *common, "--out",
                               str(tmp_path / "shared"), f"--shard={i}/2"], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-500:] for o in outs]
    # 2 controllers x (2 runs + the unperturbed lap): 3 runs per shard.
    assert all("of them): 0 done, 3 to run" in o[0] for o in outs), [o[0] for o in outs]
    for controller in ("coach", "coach_drift"):
        for name in ("run_0000", "run_0001", UNPERTURBED):
            a, b = (json.loads((tmp_path / d / "runs" / controller / f"{name}.json").read_text())
                    for d in ("whole", "shared"))
            assert compare.comparable(a) == compare.comparable(b)
    whole = (tmp_path / "whole" / "results.md").read_text()
    assert (tmp_path / "shared" / "results.md").read_text() == whole
    # A bad shard is one line and writes nothing.
    bad = evaluate_py(*common, "--out", tmp_path / "bad", "--shard=3/2")
    assert bad.returncode != 0 and "--shard must be i/n" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


@pytest.mark.game
def test_the_default_time_limit_comes_from_the_track():
    # The reference's 850 steps on lighthouse's 880 m; a 2.6 km track gets three times more,
    # and two laps twice one.
    from jaxkart.collect import track_length
    from jaxkart.evaluation.protocol import time_limit

    lighthouse = track_length("lighthouse")
    assert time_limit(lighthouse) == 850 and time_limit(lighthouse, laps=2) == 1700
    assert time_limit(track_length("black_forest")) > 2500
