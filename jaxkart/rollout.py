"""The one episode loop: any actor (`jaxkart.actors`) in a SuperTuxKartEnv, for collection,
evaluation and closed-loop rollouts alike.

    result = run_episode(env, actor, seed=1234, target_return=500, record=True)
    result.record   # steps, return, finished, rescues, drift steps, timings (JSON-able)
    result.arrays   # with record=True: the episode in the store's layout (jaxkart.episode_store)

A start perturbation (`steer_perturbation`) replaces the actor's first actions once the kart can
move (the evaluation protocol's): the actor still sees every observation and is told, through
`observe`, what was really executed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from jaxkart.actors import action_vector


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
              "wall_s": round(wall, 3),
              "steps_per_s": round(info["steps"] / wall, 1) if wall > 0 else None,
              "actor_s": round(actor_s, 3), "env_s": round(env_s, 3)}
    arrays = None
    if record:
        arrays = {name: np.stack([np.asarray(v) for v in values])
                  for name, values in columns.items()}
        arrays["actions"] = arrays["actions"].astype(np.float32)
        arrays["rewards"] = arrays["rewards"].astype(np.float32)
    return EpisodeResult(result, arrays)
