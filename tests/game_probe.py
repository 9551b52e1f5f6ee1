"""Runs one check against the real game in a fresh process and prints its result as JSON.

pystk2 initialises once per process (with or without graphics), so every game test runs its
check here, in a subprocess: `python tests/game_probe.py NAME JSON_KWARGS`.
"""

from __future__ import annotations

import json
import sys
import warnings

import numpy as np


def check_env(render: bool) -> dict:
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env as gym_check_env

    import jaxkart

    env = gym.make(jaxkart.ENV_ID, track="lighthouse", laps=1, render=render, max_steps=200)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if render:
            # Rendered frames hold scenery animated on the wall clock (a bird in the sky), so
            # two resets with one seed differ by ~0.02/255 per pixel: check_env's seed
            # determinism checks cannot hold for images. Everything else is checked.
            from gymnasium.utils import env_checker as ec
            from gymnasium.utils import passive_env_checker as pc

            raw = env.unwrapped
            ec.check_action_space(raw.action_space)
            ec.check_observation_space(raw.observation_space)
            ec.check_reset_return_type(raw)
            ec.check_reset_options(raw)
            pc.env_reset_passive_checker(raw)
            pc.env_step_passive_checker(raw, raw.action_space.sample())
            ec.check_returned_data_not_reused(raw)
        else:
            gym_check_env(env.unwrapped)
    env.close()
    return {"ok": True, "warnings": [str(w.message) for w in caught]}


def drive(render: bool, steps: int, drift: bool = True, controller: str = "coach",
          seed: int = 0, track: str = "lighthouse", max_steps: int | None = 1500) -> dict:
    """Drives up to `steps` steps; returns rewards, a plain recomputation, images summary."""
    from jaxkart.controllers import Coach
    from jaxkart.env import SuperTuxKartEnv

    env = SuperTuxKartEnv(track=track, render=render, max_steps=max_steps,
                          controller="ai" if controller == "ai" else "agent")
    coach = Coach(drift=drift)
    obs, info = env.reset(seed=seed)
    coach.reset(seed)
    rewards, recomputed, positions, images = [], [], [], [obs["image"]]
    best = 0.0
    done = False
    while not done and len(rewards) < steps:
        obs, reward, terminated, truncated, info = env.step(coach.act(obs, info))
        kart = env._state.karts[0]
        # Plain recomputation of the paper's reward from the game's own distance.
        progress = max(float(kart.overall_distance), 0.0) if kart.finished_laps >= 0 else 0.0
        plain = -1.0
        if progress > best:
            plain += progress - best
            best = progress
        rewards.append(reward)
        recomputed.append(plain)
        positions.append([float(x) for x in kart.location])
        images.append(obs["image"])
        done = terminated or truncated
    env.close()
    images = np.stack(images).astype(np.float32)
    return {
        "steps": info["steps"], "finished": info["finished"], "return": info["return"],
        "rescues": info["rescues"], "rewards": rewards, "recomputed": recomputed,
        "positions": positions, "terminated": bool(terminated), "truncated": bool(truncated),
        "image_std_per_frame": images.reshape(len(images), -1).std(axis=1).tolist(),
        "image_change": [float(np.abs(images[i + 1] - images[i]).mean())
                         for i in range(len(images) - 1)],
        "image_shape": list(obs["image"].shape), "image_dtype": str(obs["image"].dtype),
    }


def second_env() -> dict:
    from jaxkart.env import SuperTuxKartEnv

    first = SuperTuxKartEnv(render=False)
    first.reset(seed=0)
    second = SuperTuxKartEnv(render=False)
    second.reset(seed=1)
    second.step({"steer": 0.0, "acceleration": 1.0, "drift": 0, "brake": 0})
    try:
        first.step({"steer": 0.0, "acceleration": 1.0, "drift": 0, "brake": 0})
    except Exception as e:  # noqa: BLE001
        return {"error": f"{type(e).__name__}: {e}"}
    return {"error": None}


def make_env(**kwargs) -> dict:
    from jaxkart.env import SuperTuxKartEnv

    try:
        SuperTuxKartEnv(**kwargs).reset(seed=0)
    except Exception as e:  # noqa: BLE001
        return {"error": f"{type(e).__name__}: {e}"}
    return {"error": None}


def vector_env(num_envs: int, steps: int) -> dict:
    from jaxkart.env import make_vector_env

    envs = make_vector_env(num_envs, track="lighthouse", render=False, max_steps=100)
    obs, info = envs.reset(seed=[0, 1][:num_envs])
    action = {"steer": np.zeros(num_envs, np.float32),
              "acceleration": np.ones(num_envs, np.float32),
              "drift": np.zeros(num_envs, np.int64), "brake": np.zeros(num_envs, np.int64)}
    speeds = []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = envs.step(action)
        speeds.append(np.linalg.norm(obs["velocity"], axis=-1).tolist())
    envs.close()
    return {"velocity_shape": list(obs["velocity"].shape), "image_shape": list(obs["image"].shape),
            "speeds": speeds}


if __name__ == "__main__":
    name, kwargs = sys.argv[1], json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}
    result = globals()[name](**kwargs)
    print("RESULT " + json.dumps(result))
