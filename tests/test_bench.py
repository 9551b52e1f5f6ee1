"""jaxkart.bench: every part runs at a tiny size and the JSON is complete (not the numbers); sizes
come from flags."""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from jaxkart import determinism, malloc
from jaxkart.bench import report, settings, train

ROOT = Path(__file__).resolve().parents[1]


def test_check_complete_finds_missing_and_bad_fields():
    assert report.check_complete({}, ["train"]) == ["part train is missing"]
    result = {"train": {"trained": {"timesteps_per_s": 10.0, "step_s_median": 0.1,
                                    "params": 5},
                        "frozen": {"timesteps_per_s": float("nan"), "step_s_median": 0.1,
                                   "params": 5}}}
    problems = report.check_complete(result, ["train"])
    assert problems == ["train.frozen.timesteps_per_s = nan is not a positive number"]
    # only the modes that ran are required
    result["settings"] = {"modes": ["trained"]}
    assert report.check_complete(result, ["train"]) == []
    policy = {"policy": {"kv_cache": {"10": {"median_ms": 1.0, "p99_ms": 2.0}},
                         "window": {"K": 4}, "naive": {"10": {"median_ms": 0.0, "p99_ms": 1.0}},
                         "floors": {"image_embedding_ms": 1.0}}}
    problems = report.check_complete(policy, ["policy"])
    assert problems == ["policy.window has no steps", "policy.naive.10 has no latencies",
                        "policy.floors.cache_read_ms is missing"]


def test_bad_arguments_fail_with_one_line(tmp_path):
    for args, message in ((["--parts", "train,nope"], "unknown part"),
                          (["--repeats", "0"], "--repeats must be >= 1"),
                          (["--out", str(tmp_path)], "is a directory"),
                          (["--malloc", "jemalloc"], "--malloc must be one of"),
                          (["--modes", "frozen,both"], "--modes takes trained and/or frozen"),
                          (["--policy-steps", "10,x"], "--policy-steps takes ints"),
                          (["--short", "--policy-steps", "20"], "exceed --policy-max-steps")):
        proc = subprocess.run([sys.executable, "-m", "jaxkart.bench", *args], cwd=ROOT,
                              capture_output=True, text=True, check=False)
        assert proc.returncode == 2, proc.stderr
        assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def _settings(*flags: str) -> settings.Settings:
    parser = argparse.ArgumentParser()
    parser.add_argument("--short", action="store_true")
    settings.add_arguments(parser)
    return settings.from_arguments(parser.parse_args(list(flags)))


def test_sizes_are_flags_over_the_presets():
    assert _settings() == settings.PAPER
    assert (settings.PAPER.batch, settings.PAPER.time, settings.PAPER.repeats) == (1, 600, 5)
    assert _settings("--short") == settings.SHORT
    s = _settings("--short", "--time", "16", "--policy-steps", "1,3", "--modes", "frozen",
                  "--attention-block", "0,4")
    assert (s.model, s.time, s.policy_steps, s.modes) == ("tiny", 16, (1, 3), ("frozen",))
    assert s.window == settings.SHORT.window
    assert settings.Settings.from_dict(json.loads(json.dumps(dataclasses.asdict(s)))) == s


def test_train_variants_leave_convolutions_out_of_the_frozen_step():
    s = _settings("--conv-impl", "xla,fast", "--attention-block", "0")
    assert train.variants(s, "trained") == ({"conv_impl": "xla"}, {"conv_impl": "fast"},
                                            {"attention_block": 0})
    assert train.variants(s, "frozen") == ({"attention_block": 0},)
    assert train.variants(settings.PAPER, "frozen") == ({},)


@pytest.mark.slow
def test_train_variants_run_alternately_and_are_reported(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "jaxkart.bench", "--short", "--parts", "train",
                           "--modes", "frozen", "--attention-block", "0,4", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, check=False, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert {"frozen", "variants"} <= set(result["train"]) and "trained" not in result["train"]
    assert [v["attention_block"] for v in result["train"]["variants"]["frozen"]] == [0, 4]
    assert result["train"]["frozen"] == result["train"]["variants"]["frozen"][0]
    assert "| train step variants" in proc.stdout


@pytest.mark.slow
@pytest.mark.game
def test_short_mode_runs_every_part_and_writes_complete_json(tmp_path):
    out = tmp_path / "bench.json"
    out.write_text("{}")  # an earlier result is kept, not overwritten
    proc = subprocess.run([sys.executable, "-m", "jaxkart.bench", "--short", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, check=False, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert json.loads((tmp_path / "bench.json.previous").read_text()) == {}
    assert report.check_complete(result) == []
    assert set(report.PARTS) <= set(result)
    assert result["torch"]["trained"]["framework"] == "pytorch"
    assert result["policy"]["xla_flags"].endswith(determinism.POLICY_XLA_FLAGS)
    for mode in ("trained", "frozen"):
        assert result["derived"]["jax_over_torch"][mode] > 0
    assert "| train step |" in proc.stdout and "| game over whole laps |" in proc.stdout


def test_child_env_preloads_tcmalloc_once_and_keeps_other_preloads():
    assert malloc.child_env({"A": "1"}, "system") == {"A": "1"}
    with pytest.raises(ValueError, match="allocator must be one of"):
        malloc.child_env({}, "jemalloc")
    path = malloc.tcmalloc_path()
    assert path is not None, "scripts/setup.sh installs libtcmalloc-minimal4"
    env = malloc.child_env({"LD_PRELOAD": "/x/libother.so"}, "tcmalloc")
    assert env["LD_PRELOAD"] == f"{path}:/x/libother.so"
    assert malloc.child_env(env, "tcmalloc")["LD_PRELOAD"] == env["LD_PRELOAD"]


@pytest.mark.slow
def test_malloc_option_reaches_the_part_processes(tmp_path):
    out = tmp_path / "bench.json"
    for allocator in ("tcmalloc", "system"):
        proc = subprocess.run([sys.executable, "-m", "jaxkart.bench", "--short", "--parts",
                               "flops", "--malloc", allocator, "--out", str(out)],
                              cwd=ROOT, capture_output=True, text=True, check=False,
                              timeout=900)
        assert proc.returncode == 0, proc.stderr[-3000:]
        result = json.loads(out.read_text())
        assert result["settings"]["malloc"] == allocator
        assert result["flops"]["malloc"] == allocator  # what the child process had mapped
        assert f"allocator of every part: {allocator}" in proc.stdout
