"""What a controller does, step by step: one episode's actions, rewards and velocities,
printed every few steps (to see where two controllers part ways on a track), and its frames.

    python -m jaxkart.evaluation.trace --controller "S=dt:results/lighthouse/model#target=285" \
        --track lighthouse --seed 9000 --steps 200 --every 10
    python -m jaxkart.evaluation.trace --controller "S=dt:results/lighthouse/model" \
        --run 13 --steps 850 --from 700 --every 10 --frames runs/trace/s_run13

--seed plays that race seed without a start perturbation (an evaluation's unperturbed lap);
--run R plays the protocol's run R instead: seed base_seed + R with its start perturbation, as
an evaluation plays it (the run a row of runs.csv names). --frames writes the observed frame
of every printed step as a PNG, and sheet.png (those frames in rows of six; a rendered
controller's).

Frames, the instruction set and the policy's XLA flags are pinned as in an evaluation's worker
(jaxkart.determinism), so the trace is the lap an evaluation plays from that seed.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from jaxkart import determinism


def trace(controller: str, *, track: str, seed: int, steps: int, target_return: float = 500.0,
          difficulty: int = 0, perturbed: bool = False) -> tuple[dict, dict]:
    """(run record, episode arrays) of `controller`'s first `steps` steps of `seed`, with the
    protocol's start perturbation of that seed if `perturbed`."""
    from jaxkart import rollout
    from jaxkart.env import SuperTuxKartEnv
    from jaxkart.evaluation.episodes import make_actor
    from jaxkart.evaluation.protocol import IMAGE_SHAPE, Protocol, parse_controllers, perturbation

    [spec] = parse_controllers(controller)
    protocol = Protocol(track=track, difficulty=difficulty, max_steps=steps,
                        target_return=target_return)
    actor = make_actor(spec, protocol)
    env = SuperTuxKartEnv(track=track, render=spec.render, max_steps=steps,
                          controller=spec.env_controller, difficulty=difficulty,
                          image_shape=IMAGE_SHAPE)
    steers = (perturbation(seed, protocol.perturb_max_steps)
              if perturbed and spec.perturbable else None)
    try:
        result = rollout.run_episode(env, actor, seed=seed, record=True, steer_perturbation=steers,
                                     target_return=spec.effective_target_return(protocol))
    finally:
        env.close()
    return result.record, result.arrays


def contact_sheet(images, columns: int = 6):
    """uint8 [n, H, W, 3] -> one image of them in rows of `columns`, in order (black after
    the last)."""
    import numpy as np

    n, h, w, c = images.shape
    rows = -(-n // columns)
    sheet = np.zeros((rows * h, min(n, columns) * w, c), np.uint8)
    for i, image in enumerate(images):
        r, k = divmod(i, columns)
        sheet[r * h:(r + 1) * h, k * w:(k + 1) * w] = image
    return sheet


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controller", required=True, help="as evaluate.py takes one")
    parser.add_argument("--track", default="lighthouse")
    parser.add_argument("--seed", type=int, default=1234, help="unperturbed, this race seed")
    parser.add_argument("--run", type=int, default=None,
                        help="the protocol's run R instead: seed base_seed + R, perturbed")
    parser.add_argument("--base_seed", type=int, default=1234, help="the evaluation's, for --run")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--every", type=int, default=10)
    parser.add_argument("--from", dest="start", type=int, default=0,
                        help="print (and write frames) from this step on")
    parser.add_argument("--frames", default=None,
                        help="a new directory to write the printed steps' frames to (PNG)")
    parser.add_argument("--target_return", type=float, default=500.0)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.every < 1 or args.start < 0:
        print("trace: error: --steps and --every must be at least 1, --from at least 0",
              file=sys.stderr)
        return 2
    if args.run is not None and args.run < 0:
        print("trace: error: --run must be at least 0", file=sys.stderr)
        return 2
    frames_dir = Path(args.frames) if args.frames else None
    if frames_dir is not None and frames_dir.exists() and (
            not frames_dir.is_dir() or any(frames_dir.iterdir())):
        print(f"trace: error: {frames_dir} is not empty (or not a directory): give a new "
              "directory for --frames", file=sys.stderr)
        return 2
    perturbed = args.run is not None
    seed = args.base_seed + args.run if perturbed else args.seed
    os.environ["XLA_FLAGS"] = determinism.with_policy_xla_flags(os.environ.get("XLA_FLAGS"))
    from jaxkart.evaluation.protocol import EvaluationError, parse_controllers

    try:
        if frames_dir is not None and not parse_controllers(args.controller)[0].render:
            print(f"trace: error: {args.controller} is not rendered: it has no frames to write "
                  "(leave out --frames)", file=sys.stderr)
            return 2
        record, arrays = trace(args.controller, track=args.track, seed=seed,
                               steps=args.steps, target_return=args.target_return,
                               perturbed=perturbed)
    except (EvaluationError, ValueError) as e:
        print(f"trace: error: {e}", file=sys.stderr)
        return 2
    what = f"run {args.run} (seed {seed}, perturbed)" if perturbed else f"seed {seed}"
    print(f"{args.controller} on {args.track}, {what}: {record['steps']} steps, "
          f"return {record['return']:.1f}, rescues {record['rescues']}, "
          f"distance {record['distance']:.1f} m, finished {record['finished']}")
    print("step  steer  accel  drift  brake  reward  velocity")
    steps = range(args.start, len(arrays["actions"]), args.every)
    if frames_dir is not None:
        import imageio.v3 as iio

        frames_dir.mkdir(parents=True, exist_ok=True)
        for t in steps:
            iio.imwrite(frames_dir / f"step_{t:05d}.png", arrays["images"][t])
        if len(steps):
            iio.imwrite(frames_dir / "sheet.png", contact_sheet(arrays["images"][list(steps)]))
    for t in steps:
        a = arrays["actions"][t]
        v = " ".join(f"{x:+.1f}" for x in arrays["velocity"][t])
        print(f"{t:4d}  {a[0]:+.2f}  {a[1]:.2f}   {a[2]:.0f}      {a[3]:.0f}      "
              f"{arrays['rewards'][t]:+.2f}   {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
