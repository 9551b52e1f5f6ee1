"""Does a DT's drift decision listen to the return it is asked for? Open loop, on a store's laps.

    python -m jaxkart.return_sensitivity STORE WORKDIR [--offsets -20,0,20,40]
        [--stretch 150:190] [--which best]

Each lap of STORE is replayed through the DT of WORKDIR step by step: its frames, velocity and
rotation as observed, its executed actions put into the context (`Policy.override_action`), the
returns-to-go lowered by its true rewards, starting from the lap's own target return plus each
offset (episode meta "target_return", else its return). For every offset it records the drift
logit the DT predicts at each step, up to the end of the stretch (metres driven: the rewards'
sum plus one per step, as dataset_stats). Printed, per lap: its steps, its target, whether it
started a drift in the stretch, and the highest drift logit there under each offset; then how
far the logits move per 10 of return asked for (median and largest over the laps' steps), and
how many laps' decision in the stretch (a logit above 0) would change with the offset.

A DT trained on its own deterministic laps sees one action per state, so it can predict the
action from the state alone and ignore the return: then every offset gives the same logits.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from jaxkart import episode_store
from jaxkart.dataset_stats import distance_driven, drift_starts


def lap_target(meta: dict) -> float:
    """The return a lap was driven for (its own return where it was not a DT's)."""
    target = meta.get("target_return")
    return float(meta["return"] if target is None else target)


def replay_logits(policy, episode: Path, target: float, steps: int) -> np.ndarray:
    """The drift logits [steps] of `policy` over the first `steps` steps of a stored lap."""
    read = lambda name, **kw: np.load(episode / f"{name}.npy", allow_pickle=False, **kw)  # noqa: E731
    actions, rewards = read("actions"), read("rewards")
    images, velocity, rotation = read("images", mmap_mode="r"), read("velocity"), read("rotation")
    policy.reset(target_return=target)
    logits = np.empty(steps, np.float64)
    for t in range(steps):
        policy.act({"image": np.asarray(images[t]), "velocity": velocity[t],
                    "rotation": rotation[t]})
        logits[t] = policy.last_outputs["drift_logit"]
        steer, accel, drift, brake = (float(x) for x in actions[t])
        policy.override_action({"steer": steer, "acceleration": accel, "drift": int(drift > 0.5),
                                "brake": int(brake > 0.5)})
        policy.observe(float(rewards[t]))
    return logits


def lap_rows(store: Path, policy, offsets: list[float], stretch: tuple[float, float],
             progress=None) -> list[dict]:
    """One row per finished-or-not lap of the store: steps, target, onset in the stretch, and
    the drift logits [len(offsets), T] up to the stretch's end (T: its first step past it)."""
    rows = []
    for name in episode_store.finished_episode_names(store):
        episode = store / name
        meta = json.loads((episode / "meta.json").read_text())
        rewards = np.load(episode / "rewards.npy", allow_pickle=False)
        starts = drift_starts(np.load(episode / "actions.npy", allow_pickle=False))
        metres = distance_driven(rewards)
        steps = min(len(rewards), int(np.searchsorted(metres, stretch[1])) + 1)
        inside = (metres[:steps] >= stretch[0]) & (metres[:steps] < stretch[1])
        onset = starts[:steps]
        target = lap_target(meta)
        logits = np.stack([replay_logits(policy, episode, target + o, steps) for o in offsets])
        rows.append(dict(episode=name, steps=len(rewards), target=target,
                         onset=bool((onset & inside).any()), inside=inside, logits=logits))
        if progress is not None:
            progress.update(1)
    return rows


def summary(rows: list[dict], offsets: list[float]) -> dict:
    """How far the logits move per 10 of return (median and max over every replayed step of
    every lap, from the smallest offset to the largest), and in how many laps the decision in
    the stretch (its highest logit above 0) is not the same under every offset."""
    span = (max(offsets) - min(offsets)) / 10.0
    lo, hi = int(np.argmin(offsets)), int(np.argmax(offsets))
    moves = np.concatenate([np.abs(r["logits"][hi] - r["logits"][lo]) / span for r in rows])
    flips = sum(len({bool(m > 0) for m in r["logits"][:, r["inside"]].max(axis=1)}) > 1
                for r in rows if r["inside"].any())
    return dict(laps=len(rows), median_move_per_10=float(np.median(moves)),
                max_move_per_10=float(moves.max()), decisions_changed=int(flips))


def markdown(rows: list[dict], offsets: list[float], stretch: tuple[float, float]) -> str:
    heads = [f"max logit, {o:+g}" for o in offsets]
    lines = [f"Drift logits at {stretch[0]:g}-{stretch[1]:g} m under target offsets "
             f"{', '.join(f'{o:+g}' for o in offsets)}:", "",
             "| lap | steps | target | drift started there | " + " | ".join(heads) + " |",
             "|---" * (4 + len(heads)) + "|"]
    for r in rows:
        inside = r["logits"][:, r["inside"]]
        highest = inside.max(axis=1) if inside.size else [float("nan")] * len(offsets)
        lines.append(f"| {r['episode']} | {r['steps']} | {r['target']:g} | "
                     f"{'yes' if r['onset'] else 'no'} | "
                     + " | ".join(f"{m:.2f}" for m in highest) + " |")
    s = summary(rows, offsets)
    lines += ["", f"{s['laps']} laps: the drift logit moves a median of "
              f"{s['median_move_per_10']:.4f} (at most {s['max_move_per_10']:.3f}) per 10 of "
              f"return asked for; the decision in the stretch differs between offsets in "
              f"{s['decisions_changed']} of them."]
    return "\n".join(lines)


def _parse(argv):
    parser = argparse.ArgumentParser(prog="python -m jaxkart.return_sensitivity",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("store")
    parser.add_argument("workdir")
    parser.add_argument("--offsets", default="-20,0,20,40")
    parser.add_argument("--stretch", default="150:190", help="metres driven, START:END")
    parser.add_argument("--which", default="best", choices=("best", "latest"))
    args = parser.parse_args(argv)
    try:
        args.offsets = [float(x) for x in args.offsets.split(",")]
        start, end = (float(x) for x in args.stretch.split(":"))
    except ValueError:
        parser.error("--offsets takes numbers like -20,0,20 and --stretch START:END in metres, "
                     "e.g. 150:190")
    if len(set(args.offsets)) < 2 or not 0 <= start < end:
        parser.error("--offsets needs two different numbers at least, and --stretch "
                     "0 <= START < END")
    args.stretch = (start, end)
    return args


def replay_policy(workdir, which: str, episodes: list[Path]):
    """The DT of `workdir` (its `which` checkpoint) as a Policy long enough for the longest of
    the stored `episodes`; None, with the error printed in one line, where it cannot load."""
    from jaxkart import checkpoints, policy

    try:
        config, variables = checkpoints.load_for_inference(workdir, which)
    except checkpoints.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return None
    steps = max(json.loads((e / "meta.json").read_text())["steps"] for e in episodes)
    return policy.make_policy_fn(config, variables, target_return=0.0, max_steps=steps)


def main(argv=None) -> int:
    args = _parse(argv if argv is not None else sys.argv[1:])
    store = Path(args.store)
    if not store.is_dir() or not episode_store.finished_episode_names(store):
        print(f"error: {store} holds no finished episodes: pass an episode store",
              file=sys.stderr)
        return 2
    from tqdm import tqdm

    episodes = [store / n for n in episode_store.finished_episode_names(store)]
    pol = replay_policy(args.workdir, args.which, episodes)
    if pol is None:
        return 2
    with tqdm(total=len(episodes), desc="laps", file=sys.stderr) as bar:
        rows = lap_rows(store, pol, args.offsets, args.stretch, bar)
    print(markdown(rows, args.offsets, args.stretch))
    return 0


if __name__ == "__main__":
    sys.exit(main())
