"""The environment against the real game (headless), each check in its own process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

PROBE = Path(__file__).with_name("game_probe.py")
ROOT = PROBE.parent.parent

pytestmark = pytest.mark.game


def probe(name: str, env: dict | None = None, timeout: float = 600, **kwargs) -> dict:
    """Runs tests/game_probe.py NAME in a fresh process and returns its JSON result."""
    full_env = dict(os.environ, **(env or {}))
    proc = subprocess.run([sys.executable, str(PROBE), name, json.dumps(kwargs)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, env=full_env)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"probe {name} failed:\n{proc.stdout}\n{proc.stderr}"
    return json.loads(lines[-1][len("RESULT "):])


@pytest.mark.parametrize("render", [False, True], ids=["no_render", "render"])
def test_check_env_passes(render):
    result = probe("check_env", render=render)
    assert result["ok"]


def test_coach_laps_lighthouse_without_rendering():
    for drift in (True, False):
        result = probe("drive", render=False, steps=2000, drift=drift)
        assert result["finished"] and result["terminated"], result["steps"]
        # At difficulty 0 the coach laps in about 607 steps; 700 leaves room, a crash won't fit.
        assert 500 < result["steps"] < 700
        assert result["return"] == pytest.approx(sum(result["rewards"]), abs=1e-3)
        # A lap is worth about its length (880 m) minus one per step.
        assert result["return"] == pytest.approx(880 - result["steps"], abs=5)


def test_game_ai_laps_lighthouse():
    result = probe("drive", render=False, steps=2000, controller="ai", seed=0)
    assert result["finished"] and 500 < result["steps"] < 900


def test_reward_matches_plain_recomputation():
    result = probe("drive", render=False, steps=300, seed=3)
    np.testing.assert_allclose(result["rewards"], result["recomputed"], atol=1e-4)
    rewards = np.array(result["rewards"])
    assert (rewards[:40] == -1).all(), "no progress is paid during the countdown"
    assert rewards[100:].max() > 0, "progress must be paid once the kart drives"


def test_rendered_images_are_the_game_view_and_change():
    result = probe("drive", render=True, steps=120, seed=0)
    assert result["image_shape"] == [96, 128, 3] and result["image_dtype"] == "uint8"
    assert min(result["image_std_per_frame"]) > 10, "a frame is blank"
    change = np.array(result["image_change"])
    assert change[80:].mean() > 3 * max(change[5:30].mean(), 0.1), \
        "images must change more while the kart drives than during the countdown"
    # Rendering does not change the physics: same trajectory as without rendering.
    plain = probe("drive", render=False, steps=120, seed=0)
    np.testing.assert_allclose(result["positions"], plain["positions"], atol=1e-3)


def test_truncation_at_step_limit():
    result = probe("drive", render=False, steps=1000, max_steps=90)
    assert result["truncated"] and not result["terminated"] and result["steps"] == 90


def test_vector_env_runs_one_game_per_process():
    result = probe("vector_env", num_envs=2, steps=80)
    assert result["velocity_shape"] == [2, 3] and result["image_shape"] == [2, 96, 128, 3]
    assert min(result["speeds"][-1]) > 1.0, "both karts drive"


def test_error_unknown_track_lists_valid_ones():
    result = probe("make_env", render=False, track="no_such_track")
    assert "unknown track 'no_such_track'" in result["error"] and "lighthouse" in result["error"]


def test_error_missing_assets_says_how_to_install():
    result = probe("make_env", env={"JAXKART_STK_DATA": "/nonexistent"}, render=False)
    assert "assets not found" in result["error"]
    assert "apt-get install supertuxkart-data" in result["error"]


def test_error_no_xvfb(tmp_path):
    # A PATH with python but no Xvfb.
    (tmp_path / "bin").mkdir()
    result = probe("make_env", env={"PATH": str(tmp_path / "bin")}, render=True)
    assert "Xvfb not found" in result["error"] and "apt-get install xvfb" in result["error"]


def test_error_second_env_in_same_process():
    result = probe("second_env")
    assert result["error"] and "one race per process" in result["error"]
    assert "make_vector_env" in result["error"]
