"""The paper's experiment (configs/lighthouse/paper.py; scripts/paper_experiment.sh runs it): its
dry run is the commands the shell script ran, every override names a config field, and the
results script's dry run touches nothing."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from jaxkart import experiment

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "lighthouse" / "paper.py"
COMMANDS = Path(__file__).with_name("paper_experiment_commands.txt")
CLEAN_ENV = {k: v for k, v in os.environ.items() if not k.startswith("JAXKART_")}


def _dry_run(*args, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jaxkart.experiment", str(PAPER), "--dry_run",
                           *args], cwd=ROOT, capture_output=True, text=True, check=False,
                          env={**CLEAN_ENV, **env})


def _stages(monkeypatch, **env) -> dict[str, dict]:
    for name in [k for k in os.environ if k.startswith("JAXKART_")]:
        monkeypatch.delenv(name)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return {s["name"]: s for s in experiment.load_stages(PAPER)}


def _load_config(spec: str):
    path, _, arg = spec.partition(":")
    namespace = {}
    exec(compile((ROOT / path).read_text(), path, "exec"), namespace)  # noqa: S102
    return namespace["get_config"](arg) if arg else namespace["get_config"]()


def test_dry_run_is_the_shell_scripts_commands():
    proc = _dry_run()
    assert proc.returncode == 0, proc.stderr
    expected = [line for line in COMMANDS.read_text().splitlines() if not line.startswith("#")]
    assert proc.stdout.splitlines() == expected


def test_sizes_and_workdirs_come_from_the_environment(monkeypatch):
    stages = _stages(monkeypatch, JAXKART_PAPER_RUNS="R", JAXKART_AE_STEPS="1000")
    assert stages["ae_gray"]["workdir"] == "R/ae_gray"
    assert "--config.train.steps=1000" in stages["ae_gray"]["args"]
    assert "--config.embedding_cache=R/embeddings" in stages["drift"]["args"]


def test_stages_say_what_they_claim(monkeypatch):
    stages = _stages(monkeypatch, JAXKART_PAPER_RUNS="R")
    trained = {s["workdir"] for s in stages.values() if s["run"] == "train"}
    evaluation = " ".join(experiment.command(stages["eval"]))
    used = set(re.findall(r"(?:dt|planner):(R/\w+)", evaluation))
    assert used and used <= trained, used - trained
    line = {name: " ".join(experiment.command(s)) for name, s in stages.items()}
    # top10 keeps the best 10 %, the mix upweights the best 25 % 4x, the end-to-end run
    # unfreezes the encoder (a later flag overrides an earlier one) from drift_k60's best
    assert line["drift_k60_top10"].endswith("--config.data.top_fraction=0.1")
    assert line["drift_k60_mix"].endswith(
        "--config.data.upweight_fraction=0.25 --config.data.upweight=4")
    e2e = line["drift_k60_e2e"]
    assert e2e.rindex("frozen_encoder=False") > e2e.rindex("frozen_encoder=True")
    assert "--config.init_from=R/drift_k60 " in e2e


def test_every_override_names_a_field_of_its_config(monkeypatch):
    for name, stage in _stages(monkeypatch).items():
        if stage["run"] != "train":
            continue
        config = _load_config(stage["config"])
        for flag in stage["args"]:
            node = config
            for key in flag.removeprefix("--config.").split("=")[0].split("."):
                assert key in node, f"{name}: {flag}"
                node = node[key]


def test_wrapper_runs_the_experiment_and_refuses_unknown_stages():
    wrapper = ROOT / "scripts" / "paper_experiment.sh"
    proc = subprocess.run(["bash", str(wrapper), "--dry_run", "drift", "no_such_stage"],
                          capture_output=True, text=True, env=CLEAN_ENV, check=False)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "no_such_stage" in proc.stderr
    proc = subprocess.run(["bash", str(wrapper), "--dry_run", "drift"], capture_output=True,
                          text=True, env=CLEAN_ENV, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("python train.py --config configs/drift.py --workdir "
                                  "runs/paper/drift ")


def test_results_dry_run_touches_nothing():
    results = ROOT / "results"
    before = {p: p.stat().st_mtime_ns for p in results.rglob("*")}
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "paper_results.sh")],
                          capture_output=True, text=True, check=False,
                          env={**CLEAN_ENV, "JAXKART_PY": "echo", "JAXKART_PAPER_RUNS": "R"})
    assert proc.returncode == 0, proc.stderr
    assert {p: p.stat().st_mtime_ns for p in results.rglob("*")} == before
    assert "cp R/eval/results.md" in proc.stdout
    # The paper's evaluation goes beside the final one (results/lighthouse/summary.json).
    assert "R/eval/summary.json R/eval/*.png results/lighthouse/paper/" in proc.stdout
    assert "scripts/plot_controllers.py R/eval/summary.json" in proc.stdout
