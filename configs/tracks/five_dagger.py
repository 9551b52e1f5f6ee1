"""DAgger rounds on the five-track DT: it drives each training track, alone or mixed with the
coach, the coach labels every step, and it trains on from where it was on the coach laps and
every round's laps.

    python -m jaxkart.experiment configs/tracks/five_dagger.py
    python collect.py --config configs/tracks/five_dagger.py:candela_city_1   # one track, round 1

Why: five_tracks.py's `dt5` (1,500 steps on 150 coach laps of each of five tracks) laps
lighthouse and zengarden but finishes no lap of candela_city or fortmagma: it leaves the coach's
line at one place and never learnt to come back, since the coach laps hold no such state.

Round N on a training track (TRACKS, five_tracks.py's): GROUPS' laps driven by round N-1's DT
(round 0: five_tracks.py's `dt5`), the coach acting instead with probability 0.5 ** N at each
step in the first group (DAgger's geometric schedule) and never in the second (the DT's own
states, where it fails: recovery labels), from the protocol's start perturbation (up to 15
steps), asked for the protocol's target (evaluate_models.TARGET_PER_METRE times the track's
length). The coach's action is every step's label. Race seeds SEED + 1000 * (the track's index
in split.TRAIN) + 100 N + i, which no evaluation or screen uses.
Round N's model (R/dN): round N-1's, trained on end to end (five_tracks.py's recipe) on the coach
laps and every round's laps up to N, those UPWEIGHT times each; and in the first GRAY_ROUNDS
rounds its grayscale twin (R/dN_gray: the same data and steps, from round N-1's twin, round 0's
RGB stem summed over the colours; the paper expected gray frames to generalise better across
tracks; the RGB model alone drives the next round's laps). Each round's models are screened on
the training tracks (race seeds 9000+, 10 runs); the RGB model the screens pick (PROTOCOL_ROUND)
plays the protocol on them and on every held-out track, then the report
(results/tracks/five_dagger).
"""

from configs import collect_small
from configs.tracks import (
    collect,
    dagger,
    end_to_end,
    evaluate_models,
    five_tracks,
    multitrack,
    split,
    volume,
)

TRACKS = five_tracks.TRACKS
R = "runs/tracks/five_dagger"
DATA = "data/tracks_five_dagger"
START = f"{five_tracks.R}/{five_tracks.STAGES[-1][0]}"  # round 0's learner
ROUNDS = (("d1", 1000), ("d2", 1000), ("d3", 1000))  # each round's model: name, training steps
GRAY_ROUNDS = 2  # rounds 1..GRAY_ROUNDS train a grayscale twin too
# The round whose RGB model plays the protocol, picked on the screens alone (session 34: d2
# finished 46 of 50 screened laps, d3 45, with d3 slower on zengarden and candela_city).
PROTOCOL_ROUND = 2
GROUPS = (("mixed", 5), ("alone", 5))  # laps per track and round: mixed with the coach, alone
SEED = 5_000_000
UPWEIGHT = 3
MAX_STEPS = 1200  # above every training track's time limit (candela_city's 1,051 the longest)
TARGET = end_to_end.TARGET


def store(track: str, n: int) -> str:
    return f"{DATA}/r{n}/{track}"


def workdir(n: int, gray: bool = False) -> str:
    if n == 0:
        return START
    if gray and n > GRAY_ROUNDS:
        raise ValueError(f"round {n} has no grayscale twin (GRAY_ROUNDS = {GRAY_ROUNDS})")
    return f"{R}/{ROUNDS[n - 1][0]}" + ("_gray" if gray else "")


def get_config(arg="candela_city_1"):
    track, n = dagger.parse_round(arg, TRACKS, len(ROUNDS))
    config = collect_small.get_config()
    config.track = track
    config.store = store(track, n)
    config.base_seed = SEED + 1000 * split.TRAIN.index(track) + 100 * n
    config.max_steps = MAX_STEPS
    beta = {"mixed": 0.5 ** n, "alone": 0.0}
    config.schedule = [dict(controller="learner", learner=f"dt:{workdir(n - 1)}",
                            beta=beta[group], drift=True,
                            target_per_metre=[evaluate_models.TARGET_PER_METRE],
                            perturb_max_steps=15, round=n, episodes=episodes)
                       for group, episodes in GROUPS]
    return config


def train_round(n: int, gray: bool = False) -> dict:
    """Round n's model; `gray`: its grayscale twin (the same data and steps, from the twin of
    round n-1; round 0's RGB stem summed over the colours)."""
    rounds = [store(t, r) for r in range(1, n + 1) for t in TRACKS]
    stores = [collect.store(f"{t}_x5") for t in TRACKS] + rounds
    name, steps = ROUNDS[n - 1]
    return volume.train(name + ("_gray" if gray else ""), *volume.END_TO_END,
                        *([multitrack.GRAY] if gray else []), f"--config.train.steps={steps}",
                        "--config.train.eval_every=250", "--config.train.checkpoint_every=100",
                        f"--config.data.upweight={UPWEIGHT}", "--config.data.upweight_fraction=1.0",
                        f"--config.data.upweight_stores={','.join(rounds)}",
                        workdir=workdir(n, gray), store=",".join(stores),
                        init_from=workdir(n - 1, gray))


def _evaluate(name: str, track: str, models: str, runs: int, out: str, *extra) -> dict:
    return end_to_end.evaluate_stage(name, track, f"coach,coach_drift,ai,{models}", runs, out,
                                     *extra)


def stages():
    out = [s for s in five_tracks.stages() if s["run"] in ("collect", "train")]
    for n, (name, _) in enumerate(ROUNDS, 1):
        out += [dict(name=f"collect_{t}_{name}", run="collect",
                     config=f"configs/tracks/five_dagger.py:{t}_{n}") for t in TRACKS]
        out += [train_round(n)] + ([train_round(n, gray=True)] if n <= GRAY_ROUNDS else [])
        # every round so far, RGB and gray, so that one table per track holds them all (an
        # evaluation rerun with a controller more plays only that one)
        models = ",".join(f"DriftModel_5tracks_{m}{g}=dt:{workdir(k, bool(g))}{TARGET}"
                          for k, (m, _) in enumerate(ROUNDS[:n], 1)
                          for g in ("", "_gray")[:1 + (k <= GRAY_ROUNDS)])
        out += [_evaluate(f"screen_{name}_{t}", t, models, 10, f"{R}/screen/{t}",
                          "--base_seed", "9000") for t in TRACKS]
    model = f"DriftModel_5tracks_dagger=dt:{workdir(PROTOCOL_ROUND)}{TARGET}"
    out += [_evaluate(f"eval_{t}", t, model, 20, f"{R}/eval/{t}") for t in TRACKS]
    out += [_evaluate(f"heldout_{t}", t, model, 20, f"{R}/eval/{t}") for t in end_to_end.HELD_OUT]
    return out + [dict(name="report", run="report", module="jaxkart.track_report",
                       args=["--evals", f"{R}/eval", "--out", "results/tracks/five_dagger",
                             "--train", ",".join(TRACKS)])]
