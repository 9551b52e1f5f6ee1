"""Controllers that drive the environment to produce data: the aim-point coach and the game AI.

A controller is an object with `reset(seed)` and `act(obs, info) -> action dict`; the game AI is
driven by the game itself (environment `controller="ai"`), so its `act` returns nothing useful
and the action recorded is the one the game reports in `info["ai_action"]`.
"""

from __future__ import annotations

import math

import numpy as np

# Exploration noise of the reference code: per episode noise = U(0,1)^2 * NOISE_SCALE * level,
# then every step adds N(0, noise[0]) to both aim coordinates and N(0, noise[1]) to the speed.
NOISE_SCALE = (0.1, 5.0)
NOISE_LEVELS = {"none": 0.0, "medium": 0.5, "high": 1.0}


def coach_action(aim: np.ndarray, speed: float, drift: bool = True) -> dict:
    """The reference's aim-point heuristic for one step.

    Args:
      aim: (x, y) aim point in [-1, 1]; x > 0 means the road ahead is to the right.
      speed: |velocity| in m/s (noise already added).
      drift: allow drifting (the "no drift" coach never drifts).
    """
    aim_x = float(aim[0])
    ax = abs(aim_x)
    if speed <= 8:
        acceleration = 1.0
    elif speed < 35 and ax < 0.4:
        acceleration = 1.0
    else:
        acceleration = 0.0
    return {
        "steer": float(np.clip(math.tanh(speed * aim_x), -1.0, 1.0)),
        "acceleration": acceleration,
        "drift": int(drift and (ax > 0.2 or (ax > 0.15 and speed > 15))),
        "brake": int(speed > 20 and ax > 0.4),
    }


class Coach:
    """The aim-point coach, with the exact aim point from the track and optional noise.

    Args:
      drift: drift on (the heuristic decides) or off (never drifts).
      noise_level: multiplier nm of the reference noise (0: none, 0.5: medium, 1: high).
    """

    name = "coach"

    def __init__(self, drift: bool = True, noise_level: float = 0.0):
        self.drift, self.noise_level = bool(drift), float(noise_level)
        self.noise = np.zeros(2)
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int | None = None) -> None:
        """Draws this episode's noise level from `seed` (the same seed: the same noise)."""
        self.rng = np.random.default_rng(seed)
        self.noise = self.rng.uniform(0, 1) ** 2 * np.asarray(NOISE_SCALE) * self.noise_level

    def act(self, obs: dict, info: dict) -> dict:
        aim = np.asarray(info["aim"], np.float64)
        speed = float(np.linalg.norm(obs["velocity"]))
        if self.noise_level > 0:
            aim = aim + self.rng.normal(0.0, self.noise[0], 2)
            speed = speed + self.rng.normal(0.0, self.noise[1])
        return coach_action(aim, speed, self.drift)

    def describe(self) -> dict:
        return {"controller": self.name, "drift": self.drift, "noise_level": self.noise_level,
                "noise": [float(x) for x in self.noise]}


class GameAI:
    """The game's own AI (the environment must be made with controller="ai")."""

    name = "ai"
    env_controller = "ai"

    def __init__(self, difficulty: int = 0):
        self.difficulty = int(difficulty)

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs: dict, info: dict) -> dict:
        return {"steer": 0.0, "acceleration": 0.0, "drift": 0, "brake": 0}  # ignored by the env

    def describe(self) -> dict:
        return {"controller": self.name, "difficulty": self.difficulty}
