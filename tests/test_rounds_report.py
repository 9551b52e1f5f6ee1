"""The closed-loop report: rows grouped by model and round, stage times from the logs."""

from __future__ import annotations

import json

from jaxkart import rounds_report


def row(name, median, finish=1.0):
    return {"controller": name, "kind": "x", "runs": 20, "finish_rate": finish,
            "mean_rescues": 0.0, "drift_share": 0.1,
            "steps": {"median": median, "mean": median, "min": median - 3}}


def test_report_groups_rounds_and_reads_stage_times(tmp_path):
    table = [row("coach", 609), row("coach_drift", 606), row("ai", 666),
             row("Planner_r1", 673.5, 0.9), row("Planner_r0", 707.5, 0.6),
             row("DriftModel_r0", 609), row("DriftModel_r1_expert", 604), row("other", 1)]
    families = rounds_report.rounds_by_family(table)
    assert [r for r, _ in families["Planner"]] == [0, 1]
    # A variant starts from its family's round 0.
    assert [r["controller"] for _, r in families["DriftModel_expert"]] == [
        "DriftModel_r0", "DriftModel_r1_expert"]
    assert "other" not in str(families)
    log = tmp_path / "lane.log"
    log.write_text("== ae: exit 0 after 180 s\n== ae: exit 0 after 2 s\n"
                   "== planner_r1: exit 1 after 50 s\nnoise\n")
    times = tmp_path / "times.jsonl"
    times.write_text(json.dumps({"stage": "planner_r1", "seconds": 150.0, "exit": 0}) + "\n")
    assert rounds_report.stage_times(times, [log]) == {"planner_r1": 150.0, "ae": 180.0}
    summary = {"table": table, "paired": [], "controllers": {
        "Planner_r0": {"workdir": str(tmp_path / "w")}}}
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "summary.json").write_text(json.dumps(summary))
    out = tmp_path / "out"
    assert rounds_report.main(["--eval", str(tmp_path / "eval"), "--out", str(out),
                               "--log", str(log), "--times", str(times)]) == 0
    text = (out / "rounds.md").read_text()
    assert "| Planner | 1 | 673.5 |" in text and "| planner_r1 | 2.5 |" in text
    assert (out / "rounds.png").read_bytes()[:4] == b"\x89PNG"
    assert rounds_report.main(["--eval", str(tmp_path / "none"), "--out", str(out)]) == 2


def test_series_name_a_lanes_rows_whatever_they_are_called(tmp_path):
    table = [row("coach_drift", 606), row("DriftModel_e2e_shipped_s0", 589, 0.9),
             row("DriftModel_e2e_r1_expert_s0", 589), row("Planner_r0", 707.5)]
    families = rounds_report.series_families(
        table, ["e2e_s0=DriftModel_e2e_shipped_s0,DriftModel_e2e_r1_expert_s0"])
    assert list(families) == ["e2e_s0"]
    assert [(r, x["controller"]) for r, x in families["e2e_s0"]] == [
        (0, "DriftModel_e2e_shipped_s0"), (1, "DriftModel_e2e_r1_expert_s0")]
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "summary.json").write_text(json.dumps({"table": table, "paired": []}))
    out = tmp_path / "out"
    args = ["--eval", str(tmp_path / "eval"), "--out", str(out), "--times", str(tmp_path / "t")]
    assert rounds_report.main([*args, "--series",
                               "e2e_s0=DriftModel_e2e_shipped_s0,DriftModel_e2e_r1_expert_s0"]) == 0
    text = (out / "rounds.md").read_text()
    assert "| e2e_s0 | 0 | 589 |" in text and "| e2e_s0 | 1 | 589 |" in text
    assert "Planner" not in text.split("## Each round")[0]  # only the series are drawn
    assert rounds_report.main([*args, "--series", "e2e_s0=DriftModel_e2e_r9_s0"]) == 2
    assert rounds_report.main([*args, "--series", "e2e_s0"]) == 2


def test_a_goal_line_names_the_series_that_meet_it_at_their_last_round(tmp_path):
    table = [row("coach_drift", 606), row("a_r0", 599), row("a_r1", 580),
             row("b_r0", 590), row("b_r1", 581, 0.95), row("c_r0", 580), row("c_r1", 590)]
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "summary.json").write_text(json.dumps({"table": table, "paired": []}))
    out = tmp_path / "out"
    assert rounds_report.main(["--eval", str(tmp_path / "eval"), "--out", str(out),
                               "--times", str(tmp_path / "t"), "--goal", "583",
                               "--title", "the final recipe", "--series", "A=a_r0,a_r1",
                               "--series", "B=b_r0,b_r1", "--series", "C=c_r0,c_r1"]) == 0
    text = (out / "rounds.md").read_text()
    # B is fast enough but lost a lap; C met it at round 0 only
    assert "at most 583 steps with every lap finished. Met at the last round by: A (round 1)." in text
    assert (out / "rounds.png").read_bytes()[:4] == b"\x89PNG"
