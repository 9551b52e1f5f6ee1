"""Stage: the image aim-point planner (the paper's Baseline drives the coach's heuristic from it).

    python train.py --config configs/lighthouse/planner.py:mse --workdir runs/paper/planner
    python train.py --config configs/lighthouse/planner.py:steer --workdir runs/paper/planner_steer
    python train.py --config configs/lighthouse/planner.py:dagger1 --workdir runs/closed_loop/planner_r1

"mse": aim-point MSE from the autoencoder's encoder (1500 steps); "steer": then 750 steps with
the coach's steer tanh(15 aim_x) in the loss (the planner of round 0, and the encoder of every
DT); "daggerN": DAgger round N, 750 more steps from round N-1's planner on the paper's episodes
and those of rounds 1..N (every frame labelled with the exact aim point).
"""

from configs import planner
from configs.lighthouse import paths

COMMON = dict(optim__warmup_steps=100, train__eval_every=250, train__checkpoint_every=250,
              train__max_eval_batches=50, train__progress_bar=False)


def workdir(round_: int) -> str:
    return f"{paths.RUNS}/planner_steer" if round_ == 0 else f"{paths.CLOSED}/planner_r{round_}"


def get_config(arg="steer"):
    config = paths.set_fields(planner.get_config(), data__store=paths.PAPER, **COMMON)
    if arg == "mse":
        return paths.set_fields(config, init_encoder_from=f"{paths.RUNS}/ae_rgb",
                                train__steps=1500, loss__planner_steer_speed=0.0)
    if arg == "steer":
        return paths.set_fields(config, init_from=f"{paths.RUNS}/planner", train__steps=750,
                                loss__planner_steer_speed=15.0)
    if arg.startswith("dagger"):
        n = int(arg[len("dagger"):])
        stores = [paths.PAPER] + [f"{paths.DAGGER_DATA}/planner_r{r}" for r in range(1, n + 1)]
        return paths.set_fields(config, init_from=workdir(n - 1), data__store=",".join(stores),
                                train__steps=750, loss__planner_steer_speed=15.0)
    raise ValueError(f"unknown planner stage {arg!r}: mse, steer or daggerN")
