"""The one episode loop: any actor (`jaxkart.actors`) in a SuperTuxKartEnv, for collection,
evaluation and closed-loop rollouts alike.

    result = run_episode(env, actor, seed=1234, target_return=500, record=True)
    result.record   # steps, return, finished, rescues, drift steps, digests, timings (JSON-able)
    result.arrays   # with record=True: the episode in the store's layout (jaxkart.episode_store)

A start perturbation (`steer_perturbation`) replaces the actor's first actions once the kart can
move (the evaluation protocol's): the actor still sees every observation and is told, through
`observe`, what was really executed.

Every record carries `digests` of the whole episode, so two plays of it can be compared
exactly (jaxkart.evaluation.compare): sha256 over every observed frame ("frames", None
unrendered), over every observed velocity, rotation, aim point and reward ("state") and over
every executed action ("actions"), and each running digest's first 12 hex digits every
`every` steps ("frames_at", ...; DIGEST_EVERY, or JAXKART_DIGEST_EVERY), to tell by which step
two plays part.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass

import numpy as np

from jaxkart.actors import action_vector

DIGEST_EVERY = 50  # steps between two marks of the running digests (JAXKART_DIGEST_EVERY)


class EpisodeDigest:
    """Running sha256 digests of an episode, in three streams: the frames it observed, the
    state it observed (velocity, rotation, aim point, reward) and the actions executed; each
    marked every `every` steps. A mark after step s covers observations 0..s and actions
    0..s-1, so two plays that part first at step s in "frames" saw a different frame s."""

    STREAMS = ("frames", "state", "actions")

    def __init__(self, rendered: bool, every: int | None = None):
        self.every = int(every or os.environ.get("JAXKART_DIGEST_EVERY") or DIGEST_EVERY)
        if self.every < 1:
            raise ValueError(f"JAXKART_DIGEST_EVERY must be at least 1, not {self.every}")
        self.hashes = {k: hashlib.sha256() for k in self.STREAMS if rendered or k != "frames"}
        self.marks: dict[str, list[str]] = {k: [] for k in self.hashes}

    def observe(self, obs: dict, info: dict, reward: float | None = None) -> None:
        if "frames" in self.hashes:
            self.hashes["frames"].update(np.ascontiguousarray(obs["image"]).tobytes())
        state = self.hashes["state"]
        for value in (obs["velocity"], obs["rotation"], info.get("aim")):
            if value is not None:
                state.update(np.asarray(value, np.float32).tobytes())
        if reward is not None:
            state.update(np.float64(reward).tobytes())

    def act(self, executed: dict | None) -> None:
        if executed is not None:
            self.hashes["actions"].update(action_vector(executed).tobytes())

    def mark(self, steps: int, force: bool = False) -> None:
        if force or steps % self.every == 0:
            for k, h in self.hashes.items():
                self.marks[k].append(h.copy().hexdigest()[:12])

    def record(self, steps: int) -> dict:
        if steps % self.every:
            self.mark(steps, force=True)  # the end
        out = {"every": self.every}
        for k in self.STREAMS:
            out[k] = self.hashes[k].hexdigest() if k in self.hashes else None
            out[f"{k}_at"] = self.marks.get(k)
        return out


@dataclass
class EpisodeResult:
    record: dict  # the run record (JSON-able)
    arrays: dict | None = None  # the episode's arrays (record=True)


def run_episode(env, actor, *, seed: int, target_return: float | None = None,
                steer_perturbation: np.ndarray | None = None, record: bool = False,
                frames: list | None = None, progress=None) -> EpisodeResult:
    """Plays one episode of `actor` in `env` (a SuperTuxKartEnv made with actor.env_controller).

    steer_perturbation: steer values [n] applied (with acceleration 1) from the first step after
    the kart can move, instead of the actor's actions. None: none.
    record: also return the episode's arrays (observations before each step, the executed
    actions, rewards, the exact aim point, and the actor's labels if it has any).
    frames: a list to append every observation's image to (a video).
    progress(steps): called every 50 steps and at the end.
    """
    start = time.monotonic()
    obs, info = env.reset(seed=seed)
    actor.reset(seed, target_return)
    digest = EpisodeDigest(bool(env.render_images))
    digest.observe(obs, info)
    if frames is not None:
        frames.append(obs["image"])
    pending = list(steer_perturbation) if steer_perturbation is not None else []
    perturb_start, perturbed, moving = None, 0, False
    done, reported, truncated = False, 0, False
    drift_steps = None  # steps whose executed action drifted (None: the game AI drives)
    actor_s = env_s = 0.0
    columns: dict[str, list] = {}

    def keep(name, value):
        columns.setdefault(name, []).append(value)

    while not done:
        t0 = time.perf_counter()
        action = actor.act(obs, info)
        labels = actor.labels() if record else None
        t1 = time.perf_counter()
        actor_s += t1 - t0
        if moving and pending:
            perturb_start = info["steps"] if perturb_start is None else perturb_start
            action = {"steer": float(pending.pop(0)), "acceleration": 1.0, "drift": 0,
                      "brake": 0}
            perturbed += 1
        if record:
            if env.render_images:
                keep("images", obs["image"])
            keep("velocity", obs["velocity"])
            keep("rotation", obs["rotation"])
            keep("aim_points", info["aim"])
            for name, value in (labels or {}).items():
                keep(name, value)
        t2 = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(action)
        env_s += time.perf_counter() - t2
        executed = info.get("ai_action", action)
        if action is not None:
            drift_steps = (drift_steps or 0) + int(bool(action["drift"]))
        t3 = time.perf_counter()
        actor.observe(executed, reward)
        actor_s += time.perf_counter() - t3
        digest.act(executed)
        digest.observe(obs, info, reward)
        digest.mark(int(info["steps"]))
        if record:
            keep("actions", action_vector(executed))
            keep("rewards", reward)
        if frames is not None:
            frames.append(obs["image"])
        if not moving and pending:
            moving = bool(info["can_move"])
        done = terminated or truncated
        if progress is not None and (info["steps"] - reported >= 50 or done):
            progress(info["steps"] - reported)
            reported = info["steps"]
    wall = time.monotonic() - start
    result = {"seed": int(seed), "steps": int(info["steps"]), "return": float(info["return"]),
              "finished": bool(info["finished"]), "truncated": bool(truncated),
              "rescues": int(info["rescues"]), "distance": float(info["distance"]),
              "finish_time": info["finish_time"], "drift_steps": drift_steps,
              "perturb_steps": perturbed, "perturb_start": perturb_start,
              "digests": digest.record(int(info["steps"])), "wall_s": round(wall, 3),
              "steps_per_s": round(info["steps"] / wall, 1) if wall > 0 else None,
              "actor_s": round(actor_s, 3), "env_s": round(env_s, 3)}
    arrays = None
    if record:
        arrays = {name: np.stack([np.asarray(v) for v in values])
                  for name, values in columns.items()}
        arrays["actions"] = arrays["actions"].astype(np.float32)
        arrays["rewards"] = arrays["rewards"].astype(np.float32)
    return EpisodeResult(result, arrays)
