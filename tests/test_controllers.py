"""The aim-point coach (docs: reference-system.md, "The coach") and the game-AI controller.

Rules, with v = |velocity| (+ noise) and ax = |aim_x|:
  acceleration = 1 if v <= 8; else 1 if v < 35 and ax < 0.4; else 0
  steer = tanh(v * aim_x)
  drift = ax > 0.2 or (ax > 0.15 and v > 15); never in "no drift" mode
  brake = v > 20 and ax > 0.4
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from jaxkart import controllers
from jaxkart.controllers import NOISE_SCALE, Coach, GameAI, coach_action


def act(aim_x: float, speed: float, drift: bool = True, aim_y: float = 0.0) -> dict:
    return coach_action(np.array([aim_x, aim_y]), speed, drift)


def observation(speed: float) -> dict:
    """An observation whose velocity has norm `speed` (not along one axis only)."""
    return {"velocity": np.array([0.6, 0.0, 0.8], np.float32) * speed,
            "image": np.zeros((96, 128, 3), np.uint8),
            "rotation": np.array([0, 0, 0, 1], np.float32)}


# --- acceleration ------------------------------------------------------------------------------

@pytest.mark.parametrize("speed,aim_x,expected", [
    (0.0, 0.9, 1.0),     # slow: full throttle whatever the aim
    (8.0, 0.9, 1.0),     # v <= 8 includes 8
    (8.001, 0.9, 0.0),   # just above 8 on a sharp bend: coast
    (8.001, 0.39, 1.0),  # above 8, ax < 0.4: throttle
    (20.0, 0.4, 0.0),    # ax < 0.4 is strict
    (20.0, -0.4, 0.0),   # |aim_x|: a left bend the same
    (34.99, -0.39, 1.0),
    (35.0, 0.0, 0.0),    # v < 35 is strict: at 35 even a straight road coasts
    (50.0, 0.0, 0.0),
])
def test_acceleration_rule_at_its_boundaries(speed, aim_x, expected):
    assert act(aim_x, speed)["acceleration"] == expected


# --- steering ------------------------------------------------------------------------------------

@pytest.mark.parametrize("speed,aim_x", [(10.0, 0.05), (10.0, -0.05), (3.0, 0.3), (25.0, 0.01),
                                         (0.0, 0.8)])
def test_steer_is_tanh_of_speed_times_aim_x(speed, aim_x):
    steer = act(aim_x, speed)["steer"]
    assert steer == pytest.approx(math.tanh(speed * aim_x), abs=1e-12)
    assert np.sign(steer) == np.sign(speed * aim_x)  # aim to the right: steer right (> 0)


def test_steer_saturates_at_plus_minus_one_and_ignores_aim_y():
    assert act(0.9, 40.0)["steer"] == pytest.approx(1.0)
    assert act(-0.9, 40.0)["steer"] == pytest.approx(-1.0)
    assert act(0.1, 10.0, aim_y=0.9) == act(0.1, 10.0, aim_y=-0.9)


# --- drift ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("speed,aim_x,expected", [
    (0.0, 0.21, 1),    # ax > 0.2 drifts at any speed
    (10.0, 0.2, 0),    # ax > 0.2 is strict, and at v <= 15 the 0.15 rule does not apply
    (10.0, -0.25, 1),
    (16.0, 0.2, 1),    # v > 15 and ax > 0.15
    (16.0, 0.15, 0),   # ax > 0.15 is strict
    (16.0, -0.151, 1),
    (15.0, 0.16, 0),   # v > 15 is strict
    (15.01, 0.16, 1),
    (30.0, 0.1, 0),    # a gentle bend never drifts
])
def test_drift_rule_at_its_boundaries(speed, aim_x, expected):
    action = act(aim_x, speed)
    assert action["drift"] == expected and isinstance(action["drift"], int)


@pytest.mark.parametrize("speed,aim_x", [(0.0, 0.21), (16.0, 0.2), (15.01, -0.16), (30.0, 0.9)])
def test_no_drift_mode_never_drifts_and_changes_nothing_else(speed, aim_x):
    with_drift, without = act(aim_x, speed, drift=True), act(aim_x, speed, drift=False)
    assert with_drift["drift"] == 1 and without["drift"] == 0
    assert {k: v for k, v in with_drift.items() if k != "drift"} == {
        k: v for k, v in without.items() if k != "drift"}


# --- brake ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("speed,aim_x,expected", [
    (20.0, 0.9, 0),     # v > 20 is strict
    (20.01, 0.4, 0),    # ax > 0.4 is strict
    (20.01, 0.41, 1),
    (30.0, -0.5, 1),
    (30.0, 0.3, 0),
    (5.0, 0.9, 0),
])
def test_brake_rule_at_its_boundaries(speed, aim_x, expected):
    action = act(aim_x, speed)
    assert action["brake"] == expected and isinstance(action["brake"], int)


def test_action_is_a_valid_environment_action():
    """Every action on a grid of speeds and aims is inside the environment's action space."""
    from jaxkart import env

    space = env.action_space()
    for speed in (0.0, 8.0, 15.0, 20.0, 35.0, 60.0):
        for aim_x in (-1.0, -0.41, -0.2, 0.0, 0.15, 0.4, 1.0):
            for drift in (True, False):
                action = act(aim_x, speed, drift)
                assert set(action) == {"steer", "acceleration", "drift", "brake"}
                sample = {"steer": np.array(action["steer"], np.float32),
                          "acceleration": np.array(action["acceleration"], np.float32),
                          "drift": action["drift"], "brake": action["brake"]}
                assert space.contains(sample), (speed, aim_x, action)


# --- the Coach object: its inputs and its noise ----------------------------------------------------

def test_coach_reads_aim_from_info_and_speed_from_the_velocity_norm():
    coach = Coach(drift=True)
    coach.reset(seed=3)
    # info["speed"] is deliberately wrong: the coach uses |obs["velocity"]| (here 16 m/s).
    action = coach.act(observation(16.0), {"aim": np.array([0.18, -0.3], np.float32),
                                          "speed": 0.0})
    expected = coach_action(np.array([0.18, -0.3], np.float32), 16.0, True)
    assert action["steer"] == pytest.approx(expected["steer"], abs=1e-6)
    assert {k: action[k] for k in ("acceleration", "drift", "brake")} == {
        "acceleration": 1.0, "drift": 1, "brake": 0}


def test_noise_level_zero_is_the_exact_heuristic():
    coach = Coach(drift=True, noise_level=0.0)
    coach.reset(seed=11)
    assert coach.describe()["noise"] == [0.0, 0.0]
    rng = np.random.default_rng(0)
    for _ in range(200):
        aim, speed = rng.uniform(-1, 1, 2), float(rng.uniform(0, 40))
        exact = coach_action(aim, float(np.linalg.norm(observation(speed)["velocity"])), True)
        assert coach.act(observation(speed), {"aim": aim}) == exact


def _actions(coach: Coach, seed: int, steps: int = 50) -> list[dict]:
    coach.reset(seed)
    rng = np.random.default_rng(99)  # the same inputs for every call
    return [coach.act(observation(float(rng.uniform(5, 30))), {"aim": rng.uniform(-0.3, 0.3, 2)})
            for _ in range(steps)]


def test_same_seed_same_noise_different_seeds_differ():
    coach = Coach(drift=True, noise_level=1.0)
    first, again = _actions(coach, seed=5), _actions(coach, seed=5)
    assert first == again
    other = _actions(Coach(drift=True, noise_level=1.0), seed=6)
    assert [a["steer"] for a in first] != [a["steer"] for a in other]
    clean = _actions(Coach(drift=True, noise_level=0.0), seed=5)
    assert [a["steer"] for a in first] != [a["steer"] for a in clean]  # the noise is applied


def test_episode_noise_is_u_squared_times_scale_times_level():
    """One U(0,1)^2 per episode scales both noises: (0.1, 5) * level, E[U^2] = 1/3."""
    draws = []
    for seed in range(400):
        full, half = Coach(noise_level=1.0), Coach(noise_level=0.5)
        full.reset(seed)
        half.reset(seed)
        noise = np.asarray(full.describe()["noise"])
        np.testing.assert_allclose(np.asarray(half.describe()["noise"]), 0.5 * noise)
        u2 = noise / np.asarray(NOISE_SCALE)
        assert u2[0] == pytest.approx(u2[1]) and 0.0 <= u2[0] <= 1.0
        draws.append(u2[0])
    assert np.mean(draws) == pytest.approx(1 / 3, abs=0.04)
    assert controllers.NOISE_LEVELS == {"none": 0.0, "medium": 0.5, "high": 1.0}


def _seed_with_noise(level: float, low: float, high: float) -> tuple[Coach, int]:
    """A coach reset to the first seed whose aim noise sd lies in [low, high]."""
    for seed in range(1000):
        coach = Coach(drift=True, noise_level=level)
        coach.reset(seed)
        if low <= coach.noise[0] <= high:
            return coach, seed
    raise AssertionError("no such seed")


def test_per_step_aim_noise_has_the_episode_sd():
    # aim (0, 0) at v = 5: atanh(steer) = (v + e_v) * e_x, whose variance is
    # (v^2 + sd_v^2) * sd_x^2 for independent e_x ~ N(0, sd_x), e_v ~ N(0, sd_v).
    coach, _ = _seed_with_noise(1.0, 0.06, 0.09)
    sd_x, sd_v = coach.noise
    speed = 5.0
    z = np.array([math.atanh(coach.act(observation(speed), {"aim": np.zeros(2)})["steer"])
                  for _ in range(4000)])
    assert z.std() == pytest.approx(math.sqrt(speed**2 + sd_v**2) * sd_x, rel=0.08)
    assert abs(z.mean()) < 0.1 * z.std()  # zero-mean


def test_per_step_speed_noise_has_the_episode_sd():
    # aim (0, 0) (ax < 0.4 always at these sds): acceleration is 0 only when v + e_v >= 35.
    coach, _ = _seed_with_noise(1.0, 0.06, 0.09)
    sd_v = coach.noise[1]
    for speed in (35.0, 31.0):
        coasting = np.mean([coach.act(observation(speed), {"aim": np.zeros(2)})["acceleration"]
                            == 0.0 for _ in range(4000)])
        expected = 0.5 * math.erfc((35.0 - speed) / (sd_v * math.sqrt(2)))  # P(e_v >= 35 - v)
        assert coasting == pytest.approx(expected, abs=0.03), speed
    # without noise the boundary is exact: always coasting at 35, never at 31
    exact = Coach(noise_level=0.0)
    exact.reset(0)
    assert exact.act(observation(35.0), {"aim": np.zeros(2)})["acceleration"] == 0.0
    assert exact.act(observation(31.0), {"aim": np.zeros(2)})["acceleration"] == 1.0


def test_no_drift_coach_never_drifts_even_with_noise():
    coach = Coach(drift=False, noise_level=1.0)
    coach.reset(2)
    rng = np.random.default_rng(1)
    actions = [coach.act(observation(float(rng.uniform(0, 40))), {"aim": rng.uniform(-1, 1, 2)})
               for _ in range(500)]
    assert all(a["drift"] == 0 for a in actions)
    assert any(a["brake"] == 1 for a in actions)  # the other rules still fire


def test_describe_records_what_the_episode_used():
    coach = Coach(drift=False, noise_level=0.5)
    coach.reset(7)
    info = coach.describe()
    assert info["controller"] == "coach" and info["drift"] is False
    assert info["noise_level"] == 0.5 and info["noise"] == [float(x) for x in coach.noise]
    assert GameAI(difficulty=2).describe() == {"controller": "ai", "difficulty": 2}
    assert GameAI.env_controller == "ai"  # the environment, not act(), drives the AI


# --- drift-hold exploration ------------------------------------------------------------------------

def _drift_run(coach: Coach, seed: int, aims: list[float], speed: float = 16.0) -> list[dict]:
    coach.reset(seed)
    return [coach.act(observation(speed), {"aim": np.array([a, 0.0])}) for a in aims]


def test_drift_hold_keeps_a_started_drift_then_cools_down():
    # One step calls for a drift (|aim_x| 0.3), then the aim point is ahead again for 80 steps.
    aims = [0.3] + [0.0] * 80
    plain = _drift_run(Coach(drift=True), 7, aims)
    assert [a["drift"] for a in plain] == [1] + [0] * 80  # the heuristic lets go at once
    lengths = set()
    for seed in range(40):
        coach = Coach(drift=True, drift_hold=30)
        drifts = [a["drift"] for a in _drift_run(coach, seed, aims)]
        held = drifts.index(0)  # the drift is one unbroken run from the first step
        assert 1 <= held <= 30 and not any(drifts[held:])
        described = coach.describe()
        assert described["drift_holds"] == 1 and described["drift_hold"] == 30
        assert described["hold_steps"] == held and 0 <= described["cooldown_steps"] <= 20
        lengths.add(held)
        # nothing but the drift flag changes
        for a, b in zip(_drift_run(Coach(drift=True, drift_hold=30), seed, aims), plain,
                        strict=True):
            assert {k: a[k] for k in ("steer", "acceleration", "brake")} == {
                k: b[k] for k in ("steer", "acceleration", "brake")}
    assert len(lengths) > 10  # drawn per episode, U{1..30}
    assert _drift_run(Coach(drift=True, drift_hold=30), 3, aims) == _drift_run(
        Coach(drift=True, drift_hold=30), 3, aims)  # a seed is one episode


def test_drift_hold_cooldown_blocks_new_drifts_and_noise_is_unchanged():
    aims = [0.3] * 200  # the heuristic wants to drift all the time
    coach = Coach(drift=True, drift_hold=10)
    drifts = np.array([a["drift"] for a in _drift_run(coach, 1, aims)])
    starts = np.flatnonzero(np.diff(np.concatenate([[0], drifts])) == 1)
    ends = np.flatnonzero(np.diff(np.concatenate([drifts, [0]])) == -1)
    described = coach.describe()
    hold, cooldown = described["hold_steps"], described["cooldown_steps"]
    assert cooldown > 0 and described["drift_holds"] == len(starts) > 5
    # one style all episode: every drift lasts H steps, every pause C steps (the last may be cut)
    assert set((ends - starts + 1)[:-1]) == {hold} and set(starts[1:] - ends[:-1] - 1) == {
        cooldown}
    # The aim and speed noise of a seed does not depend on the hold: the same steers.
    noisy = [a["steer"] for a in _actions(Coach(drift=True, noise_level=1.0), seed=5)]
    held = [a["steer"] for a in _actions(Coach(drift=True, noise_level=1.0, drift_hold=30), 5)]
    assert noisy == held


def test_drift_hold_is_refused_without_drift_or_below_zero():
    with pytest.raises(ValueError, match="drift_hold"):
        Coach(drift=False, drift_hold=10)
    with pytest.raises(ValueError, match="drift_hold"):
        Coach(drift=True, drift_hold=-1)


def test_drift_hold_with_a_fixed_cooldown_drives_one_macro_and_keeps_the_hold_draw():
    aims = [0.3] * 120  # the heuristic wants to drift all the time
    coach = Coach(drift=True, drift_hold=16, drift_hold_min=16, drift_cooldown=6)
    drifts = np.array([a["drift"] for a in _drift_run(coach, 4, aims)])
    starts = np.flatnonzero(np.diff(np.concatenate([[0], drifts])) == 1)
    ends = np.flatnonzero(np.diff(np.concatenate([drifts, [0]])) == -1)
    assert set((ends - starts + 1)[:-1]) == {16} and set(starts[1:] - ends[:-1] - 1) == {6}
    assert coach.describe()["drift_cooldown"] == 6 and coach.cooldown_steps == 6
    # A fixed cooldown leaves the hold drawn from the seed as it was.
    for seed in range(10):
        free, fixed = Coach(drift=True, drift_hold=30), Coach(drift=True, drift_hold=30,
                                                              drift_cooldown=3)
        free.reset(seed)
        fixed.reset(seed)
        assert free.hold_steps == fixed.hold_steps and fixed.cooldown_steps == 3
    for bad in (dict(drift_hold=0, drift_cooldown=3), dict(drift_hold=10, drift_cooldown=-2)):
        with pytest.raises(ValueError, match="drift_cooldown"):
            Coach(drift=True, **bad)
