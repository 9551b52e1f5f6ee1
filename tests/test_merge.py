"""jaxkart.evaluation.merge: evaluations of one protocol merged into one report, checked on the
rows they share (no game: synthetic run records through the report's own writer)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from jaxkart.evaluation import merge, report
from jaxkart.evaluation.protocol import UNPERTURBED, EvaluationError, Protocol

RUNS = 6


def _runs(name, kind, rng, target=None):
    """RUNS perturbed runs and the unperturbed lap of one controller, every CSV field set."""
    out = []
    for run in [*range(RUNS), UNPERTURBED]:
        steps = int(rng.integers(580, 700))
        perturbed = run != UNPERTURBED
        out.append({
            "controller": name, "kind": kind, "run": run,
            "seed": 1234 + (run if perturbed else 0), "perturbed": perturbed,
            "perturb_steps": int(rng.integers(1, 16)) if perturbed else None,
            "perturb_start": 50 if perturbed else None, "steps": steps,
            "return": float(np.float32(880 - steps + rng.random())),
            "finished": bool(rng.random() < 0.9), "truncated": False,
            "rescues": int(rng.integers(0, 2)), "distance": float(np.float32(879.5 + rng.random())),
            "finish_time": float(np.float32(steps / 10)), "drift_steps": int(rng.integers(0, 50)),
            "checkpoint_step": 1800 if kind == "dt" else None, "wall_s": float(rng.random()),
            "steps_per_s": 300.0, "actor_s": 0.01, "env_s": 0.5, "machine": "m1",
            "target_return": target})
    return out


def _evaluation(path, runs_by_name, protocol=None):
    records = [r for rs in runs_by_name.values() for r in rs if r["run"] != UNPERTURBED]
    unperturbed = [r for rs in runs_by_name.values() for r in rs if r["run"] == UNPERTURBED]
    specs = {name: {"kind": rs[0]["kind"], **({"target_return": rs[0]["target_return"]}
                                              if rs[0]["target_return"] else {})}
             for name, rs in runs_by_name.items()}
    report.write_results(path, records, unperturbed, protocol or Protocol(), RUNS,
                         controllers=specs)
    return records, unperturbed, specs


@pytest.fixture
def two(tmp_path):
    rng = np.random.default_rng(0)
    coaches = {name: _runs(name, name, rng) for name in ("coach", "coach_drift")}
    old = {"Old_s0": _runs("Old_s0", "dt", rng, 360.0)}
    new = {"New_s1": _runs("New_s1", "dt", rng, 360.0),
           "New_s2": _runs("New_s2", "dt", rng, 400.0)}
    a, b = tmp_path / "a", tmp_path / "b"
    _evaluation(a, {**coaches, **old})
    _evaluation(b, {**coaches, **new})
    return tmp_path, coaches, old, new


def test_a_merge_reports_what_one_evaluation_of_every_row_would(two):
    tmp_path, coaches, old, new = two
    summary = merge.merge([tmp_path / "a", tmp_path / "b"], tmp_path / "m")
    _evaluation(tmp_path / "one", {**coaches, **old, **new})
    one = json.loads((tmp_path / "one" / "summary.json").read_text())
    merged = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert [r["controller"] for r in merged["table"]] == [
        "coach", "coach_drift", "Old_s0", "New_s1", "New_s2"]
    for key in ("table", "paired", "unperturbed", "controllers", "protocol"):
        assert merged[key] == one[key], key
    # results.md: one evaluation's, and a line that names the inputs and the rows they share
    text = (tmp_path / "m" / "results.md").read_text()
    assert text.startswith(one["markdown"]) and merged["markdown"] == text
    assert "the rows they share (coach, coach_drift) played alike" in text
    assert merged["merged_from"] == [str(tmp_path / "a"), str(tmp_path / "b")]
    assert summary["table"] == one["table"]
    assert (tmp_path / "m" / "runs.csv").read_text() == (tmp_path / "one" / "runs.csv").read_text()
    # New_s2's target return came from its own evaluation's table.
    assert [r["target_return"] for r in merged["table"]][-1] == 400.0


def test_a_merge_into_one_of_its_inputs_keeps_its_rows(two):
    tmp_path, *_ = two
    merge.merge([tmp_path / "a", tmp_path / "b"], tmp_path / "a")
    rows = json.loads((tmp_path / "a" / "summary.json").read_text())["table"]
    assert [r["controller"] for r in rows] == ["coach", "coach_drift", "Old_s0", "New_s1",
                                              "New_s2"]


def test_a_merged_report_merges_again_with_rows_of_no_machine(two):
    """Rows from evaluations that did not record a machine come back from runs.csv with an
    empty cell; the merged report with them merges again (session 29 found it did not)."""
    tmp_path, coaches, old, new = two
    unrecorded = {k: [dict(r, machine=None) for r in v] for k, v in old.items()}
    _evaluation(tmp_path / "u", {**coaches, **unrecorded})
    merge.merge([tmp_path / "u", tmp_path / "b"], tmp_path / "u")
    merge.merge([tmp_path / "u", tmp_path / "b"], tmp_path / "u")  # again: nothing new, no error
    merged = json.loads((tmp_path / "u" / "summary.json").read_text())
    assert merged["machines"] == ["m1", "unrecorded"]
    assert [r["controller"] for r in merged["table"]] == [
        "coach", "coach_drift", "Old_s0", "New_s1", "New_s2"]


def test_a_merge_that_fails_while_writing_leaves_its_output_as_it_was(two, monkeypatch):
    tmp_path, *_ = two
    before = {p.name: p.read_bytes() for p in (tmp_path / "a").iterdir()}

    def broken(*args, **kwargs):
        raise RuntimeError("the plot failed")
    monkeypatch.setattr(report, "plot_bars", broken)
    with pytest.raises(RuntimeError, match="the plot failed"):
        merge.merge([tmp_path / "a", tmp_path / "b"], tmp_path / "a")
    assert {p.name: p.read_bytes() for p in (tmp_path / "a").iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]  # no staging left behind


def test_shared_rows_that_played_differently_are_refused(two):
    tmp_path, coaches, old, new = two
    changed = {k: [dict(r) for r in v] for k, v in coaches.items()}
    changed["coach_drift"][3]["steps"] += 1  # one lap of one shared row, one step longer
    _evaluation(tmp_path / "c", {**changed, **new})
    with pytest.raises(EvaluationError, match=r"coach_drift's runs differ .* \(runs 3\)"):
        merge.merge([tmp_path / "a", tmp_path / "c"], tmp_path / "m")
    assert not (tmp_path / "m").exists()  # nothing written


def test_another_protocol_or_spec_is_refused(two):
    tmp_path, coaches, old, new = two
    _evaluation(tmp_path / "p", {**coaches, **new}, Protocol(max_steps=900))
    with pytest.raises(EvaluationError, match="another protocol"):
        merge.merge([tmp_path / "a", tmp_path / "p"], tmp_path / "m")
    # Old_s0 again, played alike, but asked for another target: another controller.
    _evaluation(tmp_path / "s", {**coaches,
                                 "Old_s0": [dict(r, target_return=400.0) for r in old["Old_s0"]]})
    with pytest.raises(EvaluationError, match="Old_s0 is a different controller"):
        merge.merge([tmp_path / "a", tmp_path / "s"], tmp_path / "m")


def test_a_rename_gives_a_row_a_new_name_in_its_place(two):
    tmp_path, coaches, old, new = two
    merge.merge([tmp_path / "a", tmp_path / "b"], tmp_path / "m",
                {"Old_s0": "Older_s0", "New_s1": "Old_s0"})
    merged = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert [r["controller"] for r in merged["table"]] == [
        "coach", "coach_drift", "Older_s0", "Old_s0", "New_s2"]
    _evaluation(tmp_path / "one", {**coaches, "Older_s0": [dict(r, controller="Older_s0")
                                                          for r in old["Old_s0"]],
                                   "Old_s0": [dict(r, controller="Old_s0") for r in new["New_s1"]],
                                   **{"New_s2": new["New_s2"]}})
    one = json.loads((tmp_path / "one" / "summary.json").read_text())
    for key in ("table", "paired", "unperturbed", "controllers"):
        assert merged[key] == one[key], key
    assert "Renamed: Old_s0 -> Older_s0, New_s1 -> Old_s0." in merged["markdown"]
    # Renamed before the comparison: a row played alike under another name is shared, and
    # checked run by run; one that played differently is refused.
    _evaluation(tmp_path / "c", {**coaches, "Alias": [dict(r, controller="Alias")
                                                      for r in old["Old_s0"]]})
    merged = merge.merge([tmp_path / "a", tmp_path / "c"], tmp_path / "m3", {"Alias": "Old_s0"})
    assert [r["controller"] for r in merged["table"]] == ["coach", "coach_drift", "Old_s0"]
    assert "the rows they share (Old_s0, coach, coach_drift)" in merged["markdown"]
    for renames, message in (({"Nope": "X"}, "no row 'Nope'"),
                             ({"New_s1": "Old_s0"}, "Old_s0's runs differ"),
                             ({"New_s1": "New_s2"}, "already has a row 'New_s2'"),
                             ({"New_s1": "X", "New_s2": "X"}, "two rows renamed to one")):
        with pytest.raises(EvaluationError, match=message):
            merge.merge([tmp_path / "a", tmp_path / "b"], tmp_path / "m2", renames)
    assert not (tmp_path / "m2").exists()


def test_the_command_refuses_bad_input_in_one_line(two, tmp_path):
    base, *_ = two
    (base / "full").mkdir()
    (base / "full" / "keep.txt").write_text("mine")
    cases = [([str(base / "a"), str(base / "nothing"), "--out", str(base / "m")], "has no"),
             ([str(base / "a"), str(base / "b"), "--out", str(base / "full")], "not empty"),
             ([str(base / "a"), str(base / "b"), "--out", str(base / "m"), "--rename", "X"],
              "takes OLD=NEW")]
    for args, message in cases:
        proc = subprocess.run([sys.executable, "-m", "jaxkart.evaluation.merge", *args],
                              capture_output=True, text=True)
        assert proc.returncode != 0
        assert proc.stderr.strip().startswith("merge: error:") and message in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert (base / "full" / "keep.txt").read_text() == "mine"
    assert not (base / "m").exists()


def test_any_two_rows_pair_run_by_run_as_the_report_pairs_them_with_a_coach(two):
    """jaxkart.evaluation.pairs: a model against its control, from an evaluation's runs.csv."""
    from jaxkart.evaluation import pairs

    base, coaches, old, _ = two
    [row] = pairs.table(base / "a", ["Old_s0:coach"])
    [expected] = [r for r in report.paired([r for r in old["Old_s0"] if r["run"] != UNPERTURBED]
                                           + [r for r in coaches["coach"]
                                              if r["run"] != UNPERTURBED])
                  if r["reference"] == "coach"]
    assert row == expected
    # a learned row as the reference, which the report's own table never pairs with
    [row] = pairs.table(base / "a", ["coach:Old_s0"])
    diffs = [c["steps"] - o["steps"] for c, o in zip(coaches["coach"], old["Old_s0"], strict=True)
             if c["run"] != UNPERTURBED]
    assert (row["faster"], row["slower"]) == (sum(d < 0 for d in diffs), sum(d > 0 for d in diffs))
    assert row["median_difference"] == float(np.median(diffs)) and row["pairs"] == RUNS
    for args, message in ((["Old_s0:nobody"], "has no row nobody"), (["Old_s0"], "not CONTROLLER")):
        proc = subprocess.run([sys.executable, "-m", "jaxkart.evaluation.pairs", str(base / "a"),
                               *args], capture_output=True, text=True)
        assert proc.returncode != 0 and proc.stderr.startswith("pairs: error:"), proc.stderr
        assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    out = subprocess.run([sys.executable, "-m", "jaxkart.evaluation.pairs", str(base / "a"),
                          "Old_s0:coach"], capture_output=True, text=True, check=True).stdout
    assert f"| Old_s0 | coach | {RUNS} | {expected['faster']} |" in out
