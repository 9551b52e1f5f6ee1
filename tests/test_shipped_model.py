"""The shipped lighthouse DTs (results/lighthouse/model; model_macro: the drift-macro
DriftModel; model_e2e_macro, model_e2e_shipped and model_e2e_r1: the macro data with the
encoder trained end to end, the last after a closed-loop round; model_top_c1: the fast laps'
step and a DAgger round on its own laps): small, finite, load; the first drives."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxkart import checkpoints, export

ROOT = Path(__file__).parent.parent
MODEL = ROOT / "results" / "lighthouse" / "model"
# The drift-macro DriftModel (session 13), driven with #hold=16#cooldown=6 at target 360
MACRO_MODEL = ROOT / "results" / "lighthouse" / "model_macro"
# Sessions 17 and 18, driven with #hold=16#cooldown=6 at target 300; session 19's round 1
# (DriftModel_e2e_r1_expert_s0) at target 340; session 21's DriftModel_top_c1_s0 at target 300
# and its retraining of round 1's seed 1 (DriftModel_e2e_r1_expert_s1) at target 340; session 22's
# retraining of round 1's seed 2 at target 340 and DriftModel_top_c2_s1 at target 300; session
# 23's DriftModel_top_c3_tw_s2 at target 300
E2E_MODELS = ["model_e2e_macro", "model_e2e_shipped", "model_e2e_r1", "model_top_c1",
              "model_e2e_r1_s1", "model_e2e_r1_s2", "model_top_c2_s1", "model_top_c3_tw_s2"]
# Session 23's retraining of the FullModel's round 1 (FullModel_e2e_r1_expert_s0, its
# acceleration learned too), at target 300: where configs/lighthouse/e2e_top.py's FullModel starts
FULL_MODELS = ["model_full_e2e_r1"]


@pytest.mark.parametrize("model", [MODEL, MACRO_MODEL, *(ROOT / "results" / "lighthouse" / m
                                                            for m in E2E_MODELS + FULL_MODELS)],
                         ids=["model", "model_macro", *E2E_MODELS, *FULL_MODELS])
def test_shipped_model_is_parameters_only_and_loads(model):
    info = json.loads((model / "model.json").read_text())
    assert info["task"] == "dt" and export.directory_bytes(model) <= export.MAX_BYTES
    assert not (model / "checkpoints").exists()
    config, variables = checkpoints.load_for_inference(model, "best")
    outputs = ("steer", "acceleration", "drift") if model.name in FULL_MODELS else ("steer", "drift")
    assert config.task == "dt" and tuple(config.model.predict) == outputs
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(variables))


DRIVE = """
import json, sys
from jaxkart import actors, checkpoints, policy, rollout
from jaxkart.env import SuperTuxKartEnv
config, variables = checkpoints.load_for_inference(sys.argv[1], "best")
pol = policy.make_policy_fn(config, variables, target_return=285.0, max_steps=850)
env = SuperTuxKartEnv(render=True, max_steps=int(sys.argv[2]))
record = rollout.run_episode(env, actors.PolicyActor(pol), seed=1234, target_return=285.0).record
print("RESULT " + json.dumps(record))
"""


@pytest.mark.game
def test_shipped_model_drives_a_few_hundred_steps():
    proc = subprocess.run([sys.executable, "-c", DRIVE, str(MODEL), "160"], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-3000:]
    record = json.loads(lines[-1][len("RESULT "):])
    # About 110 steps after the ~50-step countdown: on the coach's line at ~15 m/s it covers
    # well over 100 m without a rescue.
    assert record["steps"] == 160 and record["rescues"] == 0
    assert record["distance"] > 100, record
