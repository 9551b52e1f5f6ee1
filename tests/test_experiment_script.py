"""scripts/paper_experiment.sh: its stage list, and a dry run (JAXKART_PY=echo) of every stage."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "paper_experiment.sh"


def _run(*stages, **env):
    return subprocess.run(["bash", str(SCRIPT), *stages], cwd=ROOT, capture_output=True,
                          text=True, env={**os.environ, "JAXKART_PY": "echo", **env}, check=False)


def _all_stages(text: str) -> list[str]:
    return re.search(r"ALL_STAGES=\(([^)]*)\)", text).group(1).split()


def test_every_stage_function_is_listed_once_and_documented():
    text = SCRIPT.read_text()
    defined = re.findall(r"^stage_(\w+)\(\)", text, re.M)
    listed = _all_stages(text)
    assert sorted(defined) == sorted(listed)
    assert len(listed) == len(set(listed))
    header = " ".join(line.lstrip("# ") for line in text.split("# Sizes")[0].splitlines()
                      if line.startswith("# "))
    documented = header.split("Stages:")[1].replace(".", " ").split()
    assert documented == listed


def test_dry_run_prints_every_command_and_eval_uses_only_trained_workdirs():
    stages = _all_stages(SCRIPT.read_text())
    results = ROOT / "results"
    before = {p: p.stat().st_mtime_ns for p in results.rglob("*")} if results.exists() else {}
    proc = _run(*stages, JAXKART_PAPER_RUNS="R")
    assert proc.returncode == 0, proc.stderr
    # nothing ran: the results stage printed its copies instead of making them
    after = {p: p.stat().st_mtime_ns for p in results.rglob("*")} if results.exists() else {}
    assert after == before
    assert "cp R/eval/results.md" in proc.stdout
    lines = proc.stdout.splitlines()
    assert [line[3:] for line in lines if line.startswith("== ")] == stages
    trained = set(re.findall(r"--workdir (\S+)", proc.stdout))
    assert {"R/drift_k60_top10", "R/drift_k60_mix", "R/drift_k60_e2e"} <= trained
    evaluation = next(line for line in lines if line.startswith("evaluate.py"))
    used = set(re.findall(r"(?:dt|planner):(R/[\w]+)", evaluation))
    assert used and used <= trained, used - trained
    # the stages say what they claim: top10 keeps the best 10 %, the mix upweights the best
    # 25 % 4x, the end-to-end run unfreezes the encoder (a later flag overrides an earlier one)
    top10 = next(line for line in lines if "--workdir R/drift_k60_top10 " in line)
    assert top10.endswith("--config.data.top_fraction=0.1")
    mix = next(line for line in lines if "--workdir R/drift_k60_mix " in line)
    assert mix.endswith("--config.data.upweight_fraction=0.25 --config.data.upweight=4")
    e2e = next(line for line in lines if "--workdir R/drift_k60_e2e " in line)
    assert e2e.rindex("frozen_encoder=False") > e2e.rindex("frozen_encoder=True")
    assert "--config.init_from=R/drift_k60 " in e2e


def test_unknown_stage_is_refused_before_anything_runs():
    proc = _run("drift", "no_such_stage")
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1
    assert "unknown stage 'no_such_stage'" in proc.stderr
