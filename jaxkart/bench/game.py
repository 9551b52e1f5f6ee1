"""Game measurements over whole laps: steps per lap of each controller, and frames per second.

    python -m jaxkart.bench.game laps --seeds 0 1 2 3 4        # steps per lap, no rendering
    python -m jaxkart.bench.game speed                          # fps rendered / collector / none
    python -m jaxkart.bench.game speed --workers 2 --max-steps 1500

Each measurement runs in its own process (one game per process). `speed` is also the bench's
game part (`python -m jaxkart.bench --parts game`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxkart.bench.settings import Settings


def drive_lap(controller: str, seed: int, render: bool, track: str = "lighthouse",
              difficulty: int = 0, max_steps: int = 1500) -> dict:
    """One lap in this process; returns steps, finished, and per-step wall times."""
    import numpy as np

    from jaxkart.controllers import Coach
    from jaxkart.env import SuperTuxKartEnv

    kind = "ai" if controller == "ai" else "agent"
    env = SuperTuxKartEnv(track=track, render=render, controller=kind, difficulty=difficulty,
                          max_steps=max_steps)
    coach = Coach(drift=(controller == "coach_drift"))
    obs, info = env.reset(seed=seed)
    coach.reset(seed)
    times, done = [], False
    while not done:
        action = coach.act(obs, info)
        start = time.perf_counter()
        obs, _, terminated, truncated, info = env.step(action)
        times.append(time.perf_counter() - start)
        done = terminated or truncated
    env.close()
    times = np.asarray(times)
    return {"controller": controller, "seed": seed, "steps": info["steps"],
            "finished": info["finished"], "return": info["return"], "rescues": info["rescues"],
            "seconds": float(times.sum()), "median_step_s": float(np.median(times)),
            "max_step_s": float(times.max())}


def _in_subprocess(**kwargs) -> dict:
    code = ("import json, sys; from jaxkart.bench.game import drive_lap; "
            "print('RESULT ' + json.dumps(drive_lap(**json.loads(sys.argv[1]))))")
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(kwargs)], capture_output=True,
                          text=True, check=False)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"lap failed: {proc.stderr[-2000:]}")
    return json.loads(lines[-1][7:])


def lap_table(seeds, controllers=("coach", "coach_drift", "ai"), difficulty: int = 0,
              max_steps: int = 1500) -> dict:
    """Median steps per lap of lighthouse for each controller over `seeds`, no rendering."""
    table = {}
    for controller in controllers:
        runs = [_in_subprocess(controller=controller, seed=s, render=False,
                               difficulty=difficulty, max_steps=max_steps) for s in seeds]
        steps = [r["steps"] for r in runs]
        table[controller] = {"median_steps": statistics.median(steps), "steps": steps,
                             "finished": sum(r["finished"] for r in runs), "runs": len(runs)}
    return table


def speed(laps_seed: int = 0, workers: int = 2, max_steps: int = 1500) -> dict:
    """Whole-lap frames per second: one rendered env, the parallel collector, no rendering.

    max_steps < a lap (about 600) cuts every episode short (a quick check, not whole laps).
    """
    one = _in_subprocess(controller="coach", seed=laps_seed, render=True, max_steps=max_steps)
    none = _in_subprocess(controller="coach", seed=laps_seed, render=False, max_steps=max_steps)
    with tempfile.TemporaryDirectory() as tmp:
        from configs import collect_small
        from jaxkart import collect
        from jaxkart.episode_store import validate_store

        config = collect_small.get_config()
        config.store = str(Path(tmp) / "store")
        config.workers, config.max_steps = workers, max_steps
        config.schedule = [dict(controller="coach", drift=False, noise_level=0.0,
                                episodes=workers)]
        start = time.perf_counter()
        collect.collect(config)  # the parallel collector itself, in-process
        wall = time.perf_counter() - start
        frames = validate_store(Path(tmp) / "store")["steps"]
    return {
        "rendered_one_env_fps": one["steps"] / one["seconds"],
        "rendered_one_env_median_step_s": one["median_step_s"],
        "rendered_one_env_max_step_s": one["max_step_s"],
        "rendered_lap_steps": one["steps"],
        "collector_workers": workers,
        "collector_fps_total": frames / wall,
        "collector_frames": frames,
        "collector_wall_s": wall,
        "no_render_steps_per_s": none["steps"] / none["seconds"],
        "no_render_lap_steps": none["steps"],
    }


def part_game(s: Settings) -> dict:
    return speed(workers=s.collector_workers, max_steps=s.game_max_steps)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m jaxkart.bench.game",
                                     description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    laps = sub.add_parser("laps")
    laps.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    laps.add_argument("--difficulty", type=int, default=0)
    sp = sub.add_parser("speed")
    sp.add_argument("--workers", type=int, default=2, help="the parallel collector's workers")
    sp.add_argument("--seed", type=int, default=0, help="of the rendered and unrendered laps")
    for p in (laps, sp):
        p.add_argument("--max-steps", type=int, default=1500,
                       help="step limit of an episode (a lap of lighthouse is ~600)")
    args = parser.parse_args(argv)
    if args.what == "laps":
        result = lap_table(args.seeds, difficulty=args.difficulty, max_steps=args.max_steps)
    else:
        result = speed(args.seed, workers=args.workers, max_steps=args.max_steps)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
