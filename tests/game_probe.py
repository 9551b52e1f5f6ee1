"""Runs one check against the real game in a fresh process and prints its result as JSON.

pystk2 initialises once per process (with or without graphics), so every game test runs its
check here, in a subprocess: `python tests/game_probe.py NAME JSON_KWARGS`.
"""

from __future__ import annotations

import json
import sys
import warnings

import numpy as np


def check_env(render: bool, flat: bool = False) -> dict:
    """Gymnasium's own env checker on the raw environment (its seed-determinism checks
    included: two resets with one seed must give equal observations, frames too)."""
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env as gym_check_env

    import jaxkart

    env = gym.make(jaxkart.FLAT_ENV_ID if flat else jaxkart.ENV_ID, track="lighthouse", laps=1,
                   render=render, max_steps=200)
    raw, resets = env.unwrapped, []
    reset = raw.reset

    def recording_reset(**kwargs):
        obs, info = reset(**kwargs)
        resets.append((info["race_seed"], {k: np.array(v) for k, v in obs.items()}))
        return obs, info

    raw.reset = recording_reset
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            gym_check_env(raw, skip_render_check=True)
            error = None
        except Exception as e:  # noqa: BLE001
            error = f"{type(e).__name__}: {e} (resets of one race seed: {_reset_diffs(resets)})"
    env.close()
    return {"error": error, "warnings": [str(w.message) for w in caught],
            "action_space": str(env.action_space)}


def _reset_diffs(resets: list) -> list:
    """For each reset whose race seed an earlier reset had: the observation entries that differ
    from that first one's, with how many elements and by how much at most (CI once failed
    check_env's determinism check with nothing more to go on)."""
    first, diffs = {}, []
    for i, (seed, obs) in enumerate(resets):
        if seed not in first:
            first[seed] = (i, obs)
            continue
        j, base = first[seed]
        for key, value in obs.items():
            other = base[key]
            if value.shape != other.shape or not np.array_equal(value, other):
                delta = (np.abs(value.astype(np.float64) - other.astype(np.float64))
                         if value.shape == other.shape else np.array([np.inf]))
                diffs.append(f"reset {i} vs {j} (seed {seed}): {key} "
                             f"{int((delta > 0).sum())} differ, max {float(delta.max()):.3g}")
    return diffs or ["none differ"]


def lap_frames(seed: int = 7, laps_in_process: int = 2, out: str = "") -> dict:
    """Rendered noiseless drift-coach laps in this process: steps, and whether each lap's frames
    equal the first lap's bit for bit. The first lap's frames are saved to `out` (.npy)."""
    from jaxkart.controllers import Coach
    from jaxkart.env import SuperTuxKartEnv

    env = SuperTuxKartEnv(render=True, max_steps=850)
    laps = []
    for _ in range(laps_in_process):
        coach = Coach(drift=True)
        obs, info = env.reset(seed=seed)
        coach.reset(seed)
        frames, done = [obs["image"]], False
        while not done:
            obs, reward, terminated, truncated, info = env.step(coach.act(obs, info))
            frames.append(obs["image"])
            done = terminated or truncated
        laps.append((info["steps"], np.stack(frames)))
    env.close()
    if out:
        np.save(out, laps[0][1])
    first = laps[0][1]
    return {"steps": [s for s, _ in laps], "finished": bool(info["finished"]),
            "identical": [bool(f.shape == first.shape and (f == first).all()) for _, f in laps],
            "differing_frames": [int((f != first).any(axis=(1, 2, 3)).sum())
                                 if f.shape == first.shape else -1 for _, f in laps]}


def make_vec(mode: str, steps: int = 80, after_game: bool = False) -> dict:
    """gymnasium.make_vec in `mode` ("async", "vector_entry_point"), optionally from a process
    that already ran a game; its error as one line, or the karts' speeds."""
    import gymnasium as gym

    import jaxkart
    from jaxkart.env import SuperTuxKartEnv

    if after_game:
        SuperTuxKartEnv(render=False).reset(seed=0)
    try:
        envs = gym.make_vec(jaxkart.ENV_ID, num_envs=2, vectorization_mode=mode,
                            render=False, max_steps=100)
        obs, _ = envs.reset(seed=[0, 1])
        action = {"steer": np.zeros(2, np.float32), "acceleration": np.ones(2, np.float32),
                  "drift": np.zeros(2, np.int64), "brake": np.zeros(2, np.int64)}
        for _ in range(steps):
            obs, *_ = envs.step(action)
        envs.close()
    except Exception as e:  # noqa: BLE001
        return {"error": f"{type(e).__name__}: {e}".splitlines()[0]}
    return {"error": None, "speeds": np.linalg.norm(obs["velocity"], axis=-1).tolist(),
            "type": type(envs).__name__}


def spaces_only() -> dict:
    """Building an environment and reading its spaces starts no game (no Xvfb, no pystk2)."""
    from jaxkart import game
    from jaxkart.env import SuperTuxKartEnv

    env = SuperTuxKartEnv(render=True)
    result = {"observation_space": str(env.observation_space), "game_mode": game.GAME.mode,
              "display": game.GAME.display is not None}
    env.close()
    return result


def track_lists() -> dict:
    """The tracks read from the assets against the game's own list, and their kinds."""
    from jaxkart import env, game

    assets = env.list_tracks()
    game.init_game(False, 128, 96)
    import pystk2

    return {"assets": assets, "game": sorted(pystk2.list_tracks()), "kinds": env.track_kinds()}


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


def stale_gl_error() -> dict:
    """A GL error left pending before the frame is read (as the game's own drawing can leave
    one): whether PyOpenGL reports it on an unrelated call (the control), how many errors
    read_frame cleared, and whether the frame it read is the one the game drew."""
    import ctypes

    from OpenGL import GL

    from jaxkart.env import SuperTuxKartEnv, read_frame

    env = SuperTuxKartEnv(render=True, max_steps=50)
    obs, _ = env.reset(seed=3)
    raw = ctypes.CDLL("libGL.so.1")  # unchecked: the error stays pending, as the game's would
    raw.glPixelStorei(GL.GL_PACK_ALIGNMENT, 3)  # 3 is not an alignment: GL_INVALID_VALUE
    try:
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        control = None
    except GL.GLError as e:
        control = int(e.err)
    raw.glPixelStorei(GL.GL_PACK_ALIGNMENT, 3)
    raw.glPixelStorei(GL.GL_PACK_ALIGNMENT, 3)  # GL keeps one error per kind: still one
    try:
        frame = read_frame(env.image_shape)
        error = None
    except Exception as e:  # noqa: BLE001
        frame, error = None, f"{type(e).__name__}: {e}"
    env.close()
    return {"control": control, "error": error,
            "same_frame": bool(frame is not None and (frame == obs["image"]).all()),
            "frame_std": float(frame.std()) if frame is not None else 0.0}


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
