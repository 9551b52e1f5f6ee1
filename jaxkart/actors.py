"""One actor interface for everything that drives: the coach, the game AI, a trained DT, the image
planner, and mixtures of them (DAgger's beta schedule).

An actor, in the acme style::

    actor.reset(seed, target_return)    # a new episode (the seed of the race and of any noise)
    action = actor.act(obs, info)       # the action dict for this step (None: the game AI drives)
    actor.observe(executed, reward)     # what was really done (a perturbation, the expert's
                                        # step of a mixture, the AI's action) and what it earned
    actor.labels()                      # optional: per-step labels to store beside the step
    actor.describe()                    # JSON-able metadata for the episode's meta.json

`jaxkart.rollout.run_episode` is the one loop that drives any actor, for collection,
evaluation and closed-loop rollouts. The game AI needs its environment made with
controller="ai": `actor.env_controller` says which environment an actor needs.
"""

from __future__ import annotations

import numpy as np

from jaxkart import controllers


class Actor:
    """The base: a stateless actor that needs an "agent" environment."""

    name = "actor"
    env_controller = "agent"

    def reset(self, seed: int, target_return: float | None = None) -> None:
        pass

    def act(self, obs: dict, info: dict) -> dict | None:
        raise NotImplementedError

    def observe(self, executed: dict, reward: float) -> None:
        pass

    def labels(self) -> dict | None:
        """Labels of the last step (arrays by name), or None."""
        return None

    def describe(self) -> dict:
        return {"controller": self.name}


class CoachActor(Actor):
    """The aim-point coach (`controllers.Coach`): exact aim point from privileged state."""

    def __init__(self, drift: bool = True, noise_level: float = 0.0, drift_hold: int = 0,
                 drift_hold_min: int = 1, drift_cooldown: int | None = None):
        self.coach = controllers.Coach(drift=drift, noise_level=noise_level,
                                       drift_hold=drift_hold, drift_hold_min=drift_hold_min,
                                       drift_cooldown=drift_cooldown)
        self.name = "coach"

    def reset(self, seed, target_return=None):
        self.coach.reset(seed)

    def act(self, obs, info):
        return self.coach.act(obs, info)

    def describe(self):
        return self.coach.describe()


class GameAIActor(Actor):
    """The game's own AI: the environment (controller="ai") drives; `observe` gets its action."""

    name = "ai"
    env_controller = "ai"

    def __init__(self, difficulty: int = 0):
        self.difficulty = int(difficulty)

    def act(self, obs, info):
        return None

    def describe(self):
        return {"controller": self.name, "difficulty": self.difficulty}


DRIFT_FROM = ("", "aim", "exact_aim")  # PolicyActor's drift: its output, or the coach's rule


class PolicyActor(Actor):
    """A trained Decision Transformer (`jaxkart.policy.Policy`): its context holds the executed
    actions, and its return-to-go falls by each reward."""

    name = "dt"

    def __init__(self, policy, description: dict | None = None,
                 hold: tuple[int, int] | None = None, drift_from: str = ""):
        """hold=(H, C): the drift macro (controllers.DriftHold): a drift the DT starts is held
        for H steps, then none for C; its context holds the drift as executed.
        drift_from: "" (its drift output), "aim": the coach's rule (controllers.coach_drifts)
        on the aim point its aim head predicts (model.aim_head) and the kart's speed, or
        "exact_aim": that rule on the exact aim point (privileged: a diagnostic of where the
        DT's own onsets cost it, never a model's row or data); then the macro, if any."""
        self.policy = policy
        self.description = dict(description or {})
        self.hold = None if hold is None else controllers.DriftHold(*hold)
        if drift_from not in DRIFT_FROM:
            raise ValueError(f"drift_from must be one of {DRIFT_FROM}, not {drift_from!r}")
        self.drift_from = drift_from
        if self.hold is not None:
            self.description.update(hold_steps=self.hold.hold_steps,
                                    cooldown_steps=self.hold.cooldown_steps)
        if self.drift_from:
            self.description["drift_from"] = drift_from
        model_config = getattr(policy, "model_config", None)
        threshold = 0.0 if model_config is None else model_config.acceleration_threshold
        if threshold:
            self.description["acceleration_threshold"] = float(threshold)
        self._policy = self._own = self._out = None

    def reset(self, seed, target_return=None):
        self.policy.reset(target_return=target_return, seed=seed)
        if self.hold is not None:
            self.hold.reset()

    def act(self, obs, info):
        self._policy = self._own = self.policy.act(obs)
        if self.drift_from:
            if self.drift_from == "aim":
                aim = self.policy.last_outputs.get("aim")
                if aim is None:
                    raise ValueError("drift_from='aim' needs a DT with an aim head "
                                     "(--config.model.aim_head=True)")
            else:
                aim = info["aim"]
            speed = float(np.linalg.norm(obs["velocity"]))
            self._own = dict(self._own, drift=int(controllers.coach_drifts(aim[0], speed)))
        self._out = self._own if self.hold is None else self.hold(self._own)
        return self._out

    def observe(self, executed, reward):
        if executed != self._policy:  # a perturbation, the expert's step of a mixture, the
            self.policy.override_action(executed)  # hold, the drift from the aim
        if self.hold is not None and executed != self._out:
            self.hold.cancel()  # someone else acted: a drift it started was not executed
        self.policy.observe(reward)

    def describe(self):
        out = {"controller": self.name, **self.description}
        if self.hold is not None:
            out["drift_holds"] = self.hold.holds
        return out


class PlannerActor(Actor):
    """The coach's heuristic on a trained planner's aim point (`jaxkart.planner`)."""

    name = "planner"

    def __init__(self, planner, description: dict | None = None):
        self.planner = planner
        self.description = dict(description or {})
        self.last_aim = None

    def act(self, obs, info):
        self.last_aim = self.planner.predict(obs["image"])
        speed = float(np.linalg.norm(obs["velocity"]))
        return controllers.coach_action(self.last_aim, speed, self.planner.drift)

    def describe(self):
        return {"controller": self.name, "drift": self.planner.drift, **self.description}


class MixtureActor(Actor):
    """DAgger's mixture: each step the expert acts with probability `beta`, else the learner.

    Both are asked every step (the learner's context and the expert's labels need it); the
    executed action is passed to both. `labels()` gives the expert's action for every step
    ("expert_actions", the label DAgger trains on) and whether the expert acted
    ("expert_acted"). The draws come from the episode's seed: a rerun is the same episode.
    """

    def __init__(self, expert: Actor, learner: Actor, beta: float):
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], not {beta}")
        self.expert, self.learner, self.beta = expert, learner, float(beta)
        self.name = f"mixture({expert.name},{learner.name})"
        self.rng = np.random.default_rng(0)
        self._last = None

    def reset(self, seed, target_return=None):
        self.rng = np.random.default_rng([int(seed), 0xDA66E2])
        self.expert.reset(seed, target_return)
        self.learner.reset(seed, target_return)

    def act(self, obs, info):
        expert_action = self.expert.act(obs, info)
        learner_action = self.learner.act(obs, info)
        expert_acts = bool(self.rng.uniform() < self.beta)
        self._last = (expert_action, expert_acts)
        return expert_action if expert_acts else learner_action

    def observe(self, executed, reward):
        self.expert.observe(executed, reward)
        self.learner.observe(executed, reward)

    def labels(self):
        expert_action, expert_acts = self._last
        return {"expert_actions": action_vector(expert_action),
                "expert_acted": np.uint8(expert_acts)}

    def describe(self):
        return {"controller": "mixture", "beta": self.beta, "expert": self.expert.describe(),
                "learner": self.learner.describe()}


class ExplorationActor(Actor):
    """Any actor with temporally correlated steering noise: exploration for closed-loop rollouts
    (the Online DT's stochastic rollouts, here as noise on a deterministic policy).

    An Ornstein-Uhlenbeck process (mean 0, stationary std sigma, correlation time 1/theta steps)
    is added to the actor's steer, clipped to [-1, 1]. Correlated noise moves the kart onto
    other lines through a corner, which independent per-step noise averages away. sigma is drawn
    per episode from its seed, U(0, 1)^2 * max_sigma (as the coach's noise levels), so a batch
    of episodes spans gentle to wild; a rerun is the same episode. The wrapped actor observes
    the executed (noisy) action, so a DT's context holds what was really done.

    min_scale < 1 also scales the actor's steer by a factor drawn per episode, U(min_scale, 1)
    (before the noise): softer steering all lap long, a whole family of drivers around the
    actor's own, which correlated noise alone does not reach.
    """

    def __init__(self, actor: Actor, max_sigma: float, theta: float = 0.1,
                 min_scale: float = 1.0):
        if max_sigma < 0 or not 0.0 < theta <= 1.0 or not 0.0 < min_scale <= 1.0:
            raise ValueError(f"exploration needs max_sigma >= 0, theta in (0, 1] and min_scale "
                             f"in (0, 1], not {max_sigma}, {theta}, {min_scale}")
        self.actor, self.max_sigma, self.theta = actor, float(max_sigma), float(theta)
        self.min_scale = float(min_scale)
        self.name = actor.name
        self.env_controller = actor.env_controller
        self.sigma, self.scale, self._x = 0.0, 1.0, 0.0
        self.rng = np.random.default_rng(0)

    def reset(self, seed, target_return=None):
        self.rng = np.random.default_rng([int(seed), 0xE4910])
        self.sigma = float(self.rng.uniform() ** 2 * self.max_sigma)
        # Its own generator, so the noise of a seed stays what it was before scales existed.
        self.scale = (1.0 if self.min_scale == 1.0 else float(
            np.random.default_rng([int(seed), 0x5CA1E]).uniform(self.min_scale, 1.0)))
        self._x = 0.0
        self.actor.reset(seed, target_return)

    def act(self, obs, info):
        action = self.actor.act(obs, info)
        if action is None or (self.sigma == 0.0 and self.scale == 1.0):
            return action
        steer = float(action["steer"]) * self.scale
        if self.sigma > 0.0:
            decay = 1.0 - self.theta
            self._x = decay * self._x + self.sigma * np.sqrt(1.0 - decay ** 2) * self.rng.normal()
            steer += self._x
        return dict(action, steer=float(np.clip(steer, -1.0, 1.0)))

    def observe(self, executed, reward):
        self.actor.observe(executed, reward)

    def labels(self):
        return self.actor.labels()

    def describe(self):
        return {**self.actor.describe(), "steer_noise": self.sigma,
                "steer_noise_max": self.max_sigma, "steer_scale": self.scale,
                "steer_scale_min": self.min_scale}


class ExpertLabels(Actor):
    """Any actor driving alone, with the expert's action recorded beside each step as a label
    (DAgger with beta = 0, or the ODT-style self-generated episodes with coach labels)."""

    def __init__(self, actor: Actor, expert: Actor):
        self.mixture = MixtureActor(expert, actor, beta=0.0)
        self.name = actor.name
        self.env_controller = actor.env_controller

    def reset(self, seed, target_return=None):
        self.mixture.reset(seed, target_return)

    def act(self, obs, info):
        return self.mixture.act(obs, info)

    def observe(self, executed, reward):
        self.mixture.observe(executed, reward)

    def labels(self):
        return self.mixture.labels()

    def describe(self):
        return self.mixture.describe()


def action_vector(action: dict) -> np.ndarray:
    """An action dict -> float32 [4] (steer, acceleration, drift, brake), the store's layout."""
    return np.array([float(action["steer"]), float(action["acceleration"]),
                     float(int(action["drift"])), float(int(action["brake"]))], np.float32)
