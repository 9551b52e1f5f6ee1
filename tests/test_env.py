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


@pytest.mark.parametrize("render,flat", [(False, False), (True, False), (True, True)],
                         ids=["no_render", "render", "flat_actions"])
def test_gymnasium_check_env_passes(render, flat):
    # Gymnasium's own checker, its reset(seed=...) determinism checks included: with
    # rendering those compare frames, which only hold on the game's step clock.
    result = probe("check_env", render=render, flat=flat)
    assert result["error"] is None, result["error"]
    if flat:
        assert result["action_space"].startswith("Box(")


def test_check_env_fails_on_the_wall_clock():
    # The control: with the scenery animated by the wall clock (the game's own behaviour),
    # check_env's seed-determinism check fails, so the test above can fail.
    result = probe("check_env", env={"JAXKART_WALL_CLOCK": "1"}, render=True)
    assert result["error"] is not None and "deterministic" in result["error"]


def test_rendered_lap_frames_are_bit_identical(tmp_path):
    # A whole rendered lap, twice in one process and once in another: every frame equal.
    first = probe("lap_frames", laps_in_process=2, out=str(tmp_path / "a.npy"))
    assert first["finished"] and first["steps"][0] == first["steps"][1]
    assert 550 < first["steps"][0] < 700
    assert first["identical"] == [True, True], first["differing_frames"]
    second = probe("lap_frames", laps_in_process=1, out=str(tmp_path / "b.npy"))
    a = np.load(tmp_path / "a.npy", allow_pickle=False)
    b = np.load(tmp_path / "b.npy", allow_pickle=False)
    assert second["steps"] == first["steps"][:1] and a.shape == b.shape
    assert (a == b).all(), f"{int((a != b).any(axis=(1, 2, 3)).sum())} frames differ"


def test_spaces_start_no_game():
    result = probe("spaces_only")
    assert result["game_mode"] is None and not result["display"]
    assert "image" in result["observation_space"]


def test_track_list_from_assets_matches_the_game():
    result = probe("track_lists")
    assert result["assets"] == result["game"] and "lighthouse" in result["assets"]
    kinds = result["kinds"]
    assert kinds["lighthouse"] == "race" and kinds["soccer_field"] == "soccer"
    assert kinds["battleisland"] == "arena" and kinds["introcutscene"] == "cutscene"
    assert kinds["overworld"] == "internal"
    assert sum(k == "race" for k in kinds.values()) >= 15


@pytest.mark.parametrize("mode", ["async", "vector_entry_point"])
def test_gymnasium_make_vec_runs_the_game(mode):
    result = probe("make_vec", mode=mode)
    assert result["error"] is None, result["error"]
    assert min(result["speeds"]) > 1.0, "both karts drive"


def test_forked_worker_of_a_game_process_fails_at_once():
    # Gymnasium's async mode forks; a parent that already ran a game cannot be forked into a
    # game worker: one clear error, no hang (the probe's timeout would catch a hang).
    result = probe("make_vec", mode="async", after_game=True, timeout=120)
    assert result["error"] is not None and "forked" in result["error"]
    assert "spawn" in result["error"]
    # The vector entry point spawns its workers: it works from the same parent.
    result = probe("make_vec", mode="vector_entry_point", after_game=True, timeout=300)
    assert result["error"] is None, result["error"]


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
