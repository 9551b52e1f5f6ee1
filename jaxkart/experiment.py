"""Experiments as config files: an ordered list of stages, each one config file, run by one
resumable command.

    python -m jaxkart.experiment configs/lighthouse/closed_loop.py            # every stage
    python -m jaxkart.experiment configs/lighthouse/closed_loop.py planner_r1 # some of them
    python -m jaxkart.experiment configs/lighthouse/closed_loop.py --list     # what it holds
    python -m jaxkart.experiment configs/lighthouse/closed_loop.py --dry_run  # the commands

An experiment file defines `stages()`, a list of dicts:
    dict(name=..., run="collect", config="configs/...py[:arg]")
    dict(name=..., run="train", config="configs/...py[:arg]", workdir="runs/...")
    dict(name=..., run="evaluate", args=[...evaluate.py flags...])
    dict(name=..., run="report", module="jaxkart.<module>", args=[...])  (python -m; it
        reads what earlier stages wrote, so it reruns every time)
Any stage may name `skip_if`, a path from the repository root: where it exists, the stage is
done and does not run (a training whose exported model is committed, on a machine that has
lost runs/, is not trained again).
Each stage runs the project's own command (collect.py, train.py, evaluate.py) in a child
process; each of those resumes where it stopped, so rerunning the experiment after a kill
continues it, and a finished stage costs only its check. The first failing stage stops the
run with its exit code.

Experiments that share stages can run side by side (two lanes on two cores): each stage holds
an exclusive lock (runs/.experiment_locks/) on what it writes (its workdir, its evaluation
directory, or its name), so a stage another run holds is waited for, then found finished.
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import importlib.util
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = {"collect": "collect.py", "train": "train.py", "evaluate": "evaluate.py",
           "report": "-m"}


class ExperimentError(ValueError):
    """A malformed experiment file or an unknown stage name."""


def load_stages(path: str | Path) -> list[dict]:
    """The stages of an experiment file, checked (names unique, known runs, fields present)."""
    path = Path(path)
    if not path.is_file():
        raise ExperimentError(f"no experiment file {path}")
    spec = importlib.util.spec_from_file_location(f"_experiment_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))  # the experiment's configs import `configs.*`
    spec.loader.exec_module(module)
    if not hasattr(module, "stages"):
        raise ExperimentError(f"{path} defines no stages()")
    stages = list(module.stages())
    seen = set()
    for stage in stages:
        name, run = stage.get("name"), stage.get("run")
        if not name or name in seen:
            raise ExperimentError(f"{path}: stage names must be unique and set ({name!r})")
        seen.add(name)
        if run not in SCRIPTS:
            raise ExperimentError(f"{path}: stage {name}: run must be one of "
                                  f"{', '.join(SCRIPTS)}, not {run!r}")
        needed = {"collect": ("config",), "train": ("config", "workdir"),
                  "evaluate": ("args",), "report": ("module",)}[run]
        for key in needed:
            if key not in stage:
                raise ExperimentError(f"{path}: stage {name} ({run}) needs {key!r}")
        if not isinstance(stage.get("skip_if", ""), str):
            raise ExperimentError(f"{path}: stage {name}: skip_if must be a path, not "
                                  f"{stage['skip_if']!r}")
    return stages


def command(stage: dict, python: str = sys.executable) -> list[str]:
    """The command line of one stage (run from the repository root)."""
    script = [python, SCRIPTS[stage["run"]]]
    if stage["run"] == "report":
        if not str(stage["module"]).startswith("jaxkart."):
            raise ExperimentError(f"stage {stage['name']}: a report runs a jaxkart module, not "
                                  f"{stage['module']!r}")
        return script + [stage["module"], *stage.get("args", [])]
    if stage["run"] == "collect":
        return script + ["--config", stage["config"], *stage.get("args", [])]
    if stage["run"] == "train":
        return script + ["--config", stage["config"], "--workdir", stage["workdir"],
                         *stage.get("args", [])]
    return script + list(stage["args"])


LOCK_DIR = ROOT / "runs" / ".experiment_locks"
TIMES_FILE = ROOT / "runs" / "experiment_times.jsonl"  # one line per stage run: its wall time


def log_stage(stage: dict, began: float, seconds: float, code: int) -> None:
    """Appends a stage run's wall time to TIMES_FILE (a rerun of a finished stage logs its
    quick check: the report takes each stage's longest run)."""
    TIMES_FILE.parent.mkdir(parents=True, exist_ok=True)
    with open(TIMES_FILE, "a") as f:
        f.write(json.dumps({"stage": stage["name"], "run": stage["run"], "began": round(began),
                            "seconds": round(seconds, 1), "exit": code}) + "\n")


def lock_key(stage: dict) -> str:
    """What a stage writes, as a lock name: its workdir, its --out, or its name."""
    if stage["run"] == "train":
        return f"train:{stage['workdir']}"
    if stage["run"] == "evaluate" and "--out" in stage["args"]:
        return f"evaluate:{stage['args'][stage['args'].index('--out') + 1]}"
    return f"{stage['run']}:{stage['name']}"


def hold_lock(stage: dict):
    """Takes the stage's lock (waiting while another run holds it); returns the open file."""
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    key = lock_key(stage)
    path = LOCK_DIR / (hashlib.sha1(key.encode()).hexdigest()[:16] + ".lock")
    handle = open(path, "w")  # noqa: SIM115 (held for the stage's run)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print(f"== {stage['name']}: waiting for another run that holds {key}", flush=True)
        fcntl.flock(handle, fcntl.LOCK_EX)
    handle.write(f"{key}\n")
    handle.flush()
    return handle


def select(stages: list[dict], names: list[str]) -> list[dict]:
    if not names:
        return stages
    known = {s["name"]: s for s in stages}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ExperimentError(f"unknown stage(s) {', '.join(unknown)}; this experiment has: "
                              f"{', '.join(known)}")
    return [s for s in stages if s["name"] in names]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("experiment", help="an experiment file (defines stages())")
    parser.add_argument("stages", nargs="*", help="run only these stages (in file order)")
    parser.add_argument("--list", action="store_true", help="list the stages and exit")
    parser.add_argument("--dry_run", action="store_true", help="print the commands only")
    args = parser.parse_intermixed_args(argv)
    try:
        stages = select(load_stages(args.experiment), args.stages)
    except ExperimentError as e:
        print(f"experiment: error: {e}", file=sys.stderr)
        return 2
    if args.list:
        for stage in stages:
            print(f"{stage['name']:24s} {stage['run']:9s} "
                  f"{stage.get('config', '')} {stage.get('workdir', '')}".rstrip())
        return 0
    for i, stage in enumerate(stages):
        cmd = command(stage)
        line = shlex.join(["python", *cmd[1:]])
        if stage.get("skip_if") and (ROOT / stage["skip_if"]).exists():
            print(f"== [{i + 1}/{len(stages)}] {stage['name']}: done ({stage['skip_if']} exists)",
                  flush=True)
            continue
        if args.dry_run:
            print(line)
            continue
        print(f"== [{i + 1}/{len(stages)}] {stage['name']}: {line}", flush=True)
        start = time.monotonic()
        with hold_lock(stage):
            began = time.time()
            code = subprocess.call(cmd, cwd=ROOT)
            seconds = time.monotonic() - start
        print(f"== {stage['name']}: exit {code} after {seconds:.0f} s", flush=True)
        log_stage(stage, began, seconds, code)
        if code != 0:
            print(f"experiment: error: stage {stage['name']} failed (exit {code}); fix it and "
                  "rerun the same command: finished work is kept", file=sys.stderr)
            return code
    return 0


if __name__ == "__main__":
    sys.exit(main())
