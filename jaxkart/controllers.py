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
        "drift": int(drift and coach_drifts(aim_x, speed)),
        "brake": int(speed > 20 and ax > 0.4),
    }


def coach_drifts(aim_x: float, speed: float) -> bool:
    """The heuristic's drift rule: the aim point far enough to the side for the speed (also a
    DT's drift onsets from its own predicted aim point, actors.PolicyActor(drift_from="aim"))."""
    ax = abs(float(aim_x))
    return ax > 0.2 or (ax > 0.15 and speed > 15)


DRIFT_COOLDOWN_MAX = 20  # drift-hold exploration: steps without drift after a held one, U{0..20}
# The drift macro the DTs drive with (and the coach of configs/collect_hold_macro*.py): each drift
# started is held this many steps, then none for that many (DriftHold).
DRIFT_MACRO = (16, 6)


class DriftHold:
    """Holds each drift that an action starts for `hold_steps` steps, whatever the actions say
    meanwhile, then allows none for `cooldown_steps` (the coach's drift-hold exploration, and
    a DT's drift macro: its drift output then only chooses when a drift starts).

    Call it on every step's action: it returns the action to execute. `holds` counts the
    drifts held since `reset`.
    """

    def __init__(self, hold_steps: int, cooldown_steps: int):
        if int(hold_steps) < 1 or int(cooldown_steps) < 0:
            raise ValueError(f"a drift hold needs hold_steps >= 1 and cooldown_steps >= 0, not "
                             f"{hold_steps} and {cooldown_steps}")
        self.hold_steps, self.cooldown_steps = int(hold_steps), int(cooldown_steps)
        self.reset()

    def reset(self) -> None:
        self._held, self._cooldown, self.holds = 0, 0, 0

    def cancel(self) -> None:
        """Ends a hold or cooldown in progress (the action was not executed)."""
        self._held, self._cooldown = 0, 0

    def __call__(self, action: dict) -> dict:
        if self._held > 0:
            self._held -= 1
            if self._held == 0:
                self._cooldown = self.cooldown_steps
            return dict(action, drift=1)
        if self._cooldown > 0:
            self._cooldown -= 1
            return dict(action, drift=0)
        if action["drift"]:
            self._held = self.hold_steps - 1
            self.holds += 1
            if self._held == 0:
                self._cooldown = self.cooldown_steps
        return action


class Coach:
    """The aim-point coach, with the exact aim point from the track and optional noise.

    Args:
      drift: drift on (the heuristic decides) or off (never drifts).
      noise_level: multiplier nm of the reference noise (0: none, 0.5: medium, 1: high).
      drift_hold: exploration of how long a drift lasts (0: none, the heuristic's own). Once
        the heuristic starts a drift it is held for H steps, whatever the heuristic says
        meanwhile; then no drift for C steps. H ~ U{1..drift_hold} and C ~
        U{0..DRIFT_COOLDOWN_MAX} are drawn once per episode (as the noise level is), so an
        episode has one style that a model can read from its context. The heuristic lets go
        of a drift as soon as the aim point is ahead again, before the game's skid bonus
        builds up; held drifts earn it (a burst above the difficulty's top speed). Its own
        generator, drawn from the seed: the aim and speed noise of a seed is the same with or
        without it.
      drift_hold_min: the shortest hold drawn, H ~ U{drift_hold_min..drift_hold} (default 1).
      drift_cooldown: a fixed C instead of U{0..DRIFT_COOLDOWN_MAX} (None: drawn). With
        drift_hold_min == drift_hold, every episode drives one macro (H, C).
    """

    name = "coach"

    def __init__(self, drift: bool = True, noise_level: float = 0.0, drift_hold: int = 0,
                 drift_hold_min: int = 1, drift_cooldown: int | None = None):
        if int(drift_hold) < 0 or (drift_hold and not drift):
            raise ValueError(f"drift_hold must be >= 0, and 0 for a coach that never drifts, "
                             f"not {drift_hold} (drift={drift})")
        if drift_hold and not 1 <= int(drift_hold_min) <= int(drift_hold):
            raise ValueError(f"drift_hold_min must be in [1, drift_hold={drift_hold}], not "
                             f"{drift_hold_min}")
        if drift_cooldown is not None and (not drift_hold or int(drift_cooldown) < 0):
            raise ValueError(f"drift_cooldown must be >= 0, and needs drift_hold > 0, not "
                             f"{drift_cooldown} (drift_hold={drift_hold})")
        self.drift, self.noise_level = bool(drift), float(noise_level)
        self.drift_hold, self.drift_hold_min = int(drift_hold), int(drift_hold_min)
        self.drift_cooldown = None if drift_cooldown is None else int(drift_cooldown)
        self.noise = np.zeros(2)
        self.rng = np.random.default_rng(0)
        self.hold = DriftHold(1, 0)  # drawn in reset() when drift_hold > 0

    @property
    def hold_steps(self) -> int:
        """This episode's H (0: no drift-hold exploration)."""
        return self.hold.hold_steps if self.drift_hold else 0

    @property
    def cooldown_steps(self) -> int:
        """This episode's C (0: no drift-hold exploration)."""
        return self.hold.cooldown_steps if self.drift_hold else 0

    @property
    def holds(self) -> int:
        return self.hold.holds

    def reset(self, seed: int | None = None) -> None:
        """Draws this episode's noise level from `seed` (the same seed: the same noise)."""
        self.rng = np.random.default_rng(seed)
        self.noise = self.rng.uniform(0, 1) ** 2 * np.asarray(NOISE_SCALE) * self.noise_level
        if self.drift_hold:
            hold_rng = np.random.default_rng([0 if seed is None else int(seed), 0xD81F7])
            hold = int(hold_rng.integers(self.drift_hold_min, self.drift_hold + 1))
            cooldown = int(hold_rng.integers(0, DRIFT_COOLDOWN_MAX + 1))
            self.hold = DriftHold(hold, cooldown if self.drift_cooldown is None
                                  else self.drift_cooldown)
        self.hold.reset()

    def act(self, obs: dict, info: dict) -> dict:
        aim = np.asarray(info["aim"], np.float64)
        speed = float(np.linalg.norm(obs["velocity"]))
        if self.noise_level > 0:
            aim = aim + self.rng.normal(0.0, self.noise[0], 2)
            speed = speed + self.rng.normal(0.0, self.noise[1])
        action = coach_action(aim, speed, self.drift)
        return self.hold(action) if self.drift_hold else action

    def describe(self) -> dict:
        out = {"controller": self.name, "drift": self.drift, "noise_level": self.noise_level,
               "noise": [float(x) for x in self.noise]}
        if self.drift_hold:
            if self.drift_hold_min != 1:
                out["drift_hold_min"] = self.drift_hold_min
            if self.drift_cooldown is not None:
                out["drift_cooldown"] = self.drift_cooldown
            out.update(drift_hold=self.drift_hold, hold_steps=self.hold_steps,
                       cooldown_steps=self.cooldown_steps, drift_holds=self.holds)
        return out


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
