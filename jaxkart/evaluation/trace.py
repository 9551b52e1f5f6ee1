"""What a controller does, step by step: one unperturbed episode's actions, rewards and
velocities, printed every few steps (to see where two controllers part ways on a track).

    python -m jaxkart.evaluation.trace --controller "S=dt:results/lighthouse/model#target=285" \
        --track lighthouse --seed 9000 --steps 200 --every 10

Frames, the instruction set and the policy's XLA flags are pinned as in an evaluation's worker
(jaxkart.determinism), so the trace is the one an evaluation of that seed plays without its
start perturbation.
"""

from __future__ import annotations

import argparse
import os
import sys

from jaxkart import determinism


def trace(controller: str, *, track: str, seed: int, steps: int, target_return: float = 500.0,
          difficulty: int = 0) -> tuple[dict, dict]:
    """(run record, episode arrays) of `controller`'s first `steps` steps of `seed`."""
    from jaxkart import rollout
    from jaxkart.env import SuperTuxKartEnv
    from jaxkart.evaluation.episodes import make_actor
    from jaxkart.evaluation.protocol import IMAGE_SHAPE, Protocol, parse_controllers

    [spec] = parse_controllers(controller)
    protocol = Protocol(track=track, difficulty=difficulty, max_steps=steps,
                        target_return=target_return)
    actor = make_actor(spec, protocol)
    env = SuperTuxKartEnv(track=track, render=spec.render, max_steps=steps,
                          controller=spec.env_controller, difficulty=difficulty,
                          image_shape=IMAGE_SHAPE)
    try:
        result = rollout.run_episode(env, actor, seed=seed, record=True,
                                     target_return=spec.effective_target_return(protocol))
    finally:
        env.close()
    return result.record, result.arrays


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controller", required=True, help="as evaluate.py takes one")
    parser.add_argument("--track", default="lighthouse")
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--every", type=int, default=10)
    parser.add_argument("--target_return", type=float, default=500.0)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.every < 1:
        print("trace: error: --steps and --every must be at least 1", file=sys.stderr)
        return 2
    os.environ["XLA_FLAGS"] = determinism.with_policy_xla_flags(os.environ.get("XLA_FLAGS"))
    from jaxkart.evaluation.protocol import EvaluationError

    try:
        record, arrays = trace(args.controller, track=args.track, seed=args.seed,
                               steps=args.steps, target_return=args.target_return)
    except (EvaluationError, ValueError) as e:
        print(f"trace: error: {e}", file=sys.stderr)
        return 2
    print(f"{args.controller} on {args.track}, seed {args.seed}: {record['steps']} steps, "
          f"return {record['return']:.1f}, rescues {record['rescues']}")
    print("step  steer  accel  drift  brake  reward  velocity")
    for t in range(0, len(arrays["actions"]), args.every):
        a = arrays["actions"][t]
        v = " ".join(f"{x:+.1f}" for x in arrays["velocity"][t])
        print(f"{t:4d}  {a[0]:+.2f}  {a[1]:.2f}   {a[2]:.0f}      {a[3]:.0f}      "
              f"{arrays['rewards'][t]:+.2f}   {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
