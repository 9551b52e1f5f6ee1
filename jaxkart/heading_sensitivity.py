"""Does a DT steer by the world's compass heading? Open loop, on stores' laps.

    python -m jaxkart.heading_sensitivity WORKDIR STORE [STORE ...] [--angles 0,30,90,180]
        [--laps 1] [--which best]

The first --laps laps of each STORE are replayed through the DT of WORKDIR step by step (its
frames as observed, its executed actions put into the context, the returns-to-go lowered by its
rewards from the lap's own target), with the kart's velocity and rotation turned about the
world's vertical (y) by each angle: the same lap, as if the whole track had been built turned.
Printed: the mean |predicted steer - the lap's steer| per store and angle, the mean over the
stores, and the error of always steering 0 beside it.

The frames are those of the real track, so a driver that reads the road from them steers the
same at every angle; one that learnt its tracks by their compass heading does not, and on a
track it never saw that heading means nothing. A DT with model.state_frame "kart" sees no
heading at all (models.kart_frame_state): every angle gives the same steer.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from jaxkart import episode_store
from jaxkart.return_sensitivity import lap_target, replay_policy


def _product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternion products a * b, (x, y, z, w) [..., 4]."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz],
                    axis=-1)


def turned(velocity: np.ndarray, rotation: np.ndarray, degrees: float):
    """velocity [T, 3] and rotation [T, 4] (world frame, x, y, z, w) of a kart on the track
    turned by `degrees` about the vertical: (R v, q_turn * q), float32. 0: the inputs as they
    are."""
    if degrees == 0:
        return velocity, rotation
    a = np.deg2rad(degrees)
    c, s = np.cos(a), np.sin(a)
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    q_turn = np.array([0.0, np.sin(a / 2), 0.0, np.cos(a / 2)])
    return ((velocity.astype(np.float64) @ turn.T).astype(np.float32),
            _product(q_turn, rotation.astype(np.float64)).astype(np.float32))


def replay_steer(policy, episode: Path, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """(the DT's steer [T], the lap's steer [T]) over a stored lap turned by `degrees`."""
    read = lambda name, **kw: np.load(episode / f"{name}.npy", allow_pickle=False, **kw)  # noqa: E731
    meta = json.loads((episode / "meta.json").read_text())
    actions, rewards, images = read("actions"), read("rewards"), read("images", mmap_mode="r")
    velocity, rotation = turned(read("velocity"), read("rotation"), degrees)
    policy.reset(target_return=lap_target(meta))
    steer = np.empty(len(actions), np.float64)
    for t in range(len(actions)):
        steer[t] = policy.act({"image": np.asarray(images[t]), "velocity": velocity[t],
                               "rotation": rotation[t]})["steer"]
        s, accel, drift, brake = (float(x) for x in actions[t])
        policy.override_action({"steer": s, "acceleration": accel, "drift": int(drift > 0.5),
                                "brake": int(brake > 0.5)})
        policy.observe(float(rewards[t]))
    return steer, actions[:, 0].astype(np.float64)


def store_rows(policy, stores: list[Path], angles: list[float], laps: int, progress=None):
    """One row per store: its name, laps, the mean |steer error| per angle, and steering 0's."""
    rows = []
    for store in stores:
        names = episode_store.finished_episode_names(store)[:laps]
        errors = {a: [] for a in angles}
        zero = []
        for name in names:
            for a in angles:
                predicted, label = replay_steer(policy, store / name, a)
                errors[a].append(np.abs(predicted - label))
            zero.append(np.abs(label))
            if progress is not None:
                progress.update(1)
        rows.append({"store": str(store), "laps": len(names),
                     "error": {a: float(np.concatenate(errors[a]).mean()) for a in angles},
                     "zero": float(np.concatenate(zero).mean())})
    return rows


def markdown(rows: list[dict], angles: list[float]) -> str:
    head = "| store | laps | " + " | ".join(f"{a:g} deg" for a in angles) + " | steer 0 |"
    lines = [head, "|" + " --- |" * (len(angles) + 3)]
    for r in rows:
        lines.append(f"| {r['store']} | {r['laps']} | "
                     + " | ".join(f"{r['error'][a]:.4f}" for a in angles) + f" | {r['zero']:.4f} |")
    mean = {a: float(np.mean([r["error"][a] for r in rows])) for a in angles}
    lines.append("| mean | | " + " | ".join(f"{mean[a]:.4f}" for a in angles)
                 + f" | {float(np.mean([r['zero'] for r in rows])):.4f} |")
    return ("Mean |predicted steer - the lap's steer| with the track turned about the vertical "
            "(velocity and rotation turned, frames as driven):\n\n" + "\n".join(lines))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jaxkart.heading_sensitivity",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", help="a DT's training workdir or export")
    parser.add_argument("stores", nargs="+", help="episode stores whose laps are replayed")
    parser.add_argument("--angles", default="0,30,90,180", help="degrees, comma-separated")
    parser.add_argument("--laps", type=int, default=1, help="laps replayed per store")
    parser.add_argument("--which", default="best", choices=("best", "latest"))
    args = parser.parse_args(argv)
    try:
        angles = [float(a) for a in args.angles.split(",")]
    except ValueError:
        print(f"error: --angles={args.angles!r} is not a comma-separated list of degrees",
              file=sys.stderr)
        return 2
    stores = [Path(s) for s in args.stores]
    for store in stores:
        if not (store.is_dir() and episode_store.finished_episode_names(store)):
            print(f"error: {store} holds no finished episodes (not an episode store?); pass a "
                  f"store collect.py wrote", file=sys.stderr)
            return 2
    if args.laps < 1:
        print(f"error: --laps={args.laps}: replay at least 1 lap a store", file=sys.stderr)
        return 2
    from tqdm import tqdm

    episodes = [s / n for s in stores for n in episode_store.finished_episode_names(s)[:args.laps]]
    pol = replay_policy(args.workdir, args.which, episodes)
    if pol is None:
        return 2
    with tqdm(total=len(episodes), desc="laps", file=sys.stderr) as bar:
        rows = store_rows(pol, stores, angles, args.laps, bar)
    print(markdown(rows, angles))
    return 0


if __name__ == "__main__":
    sys.exit(main())
