"""DAgger on the training tracks: the multi-track DT drives each of them, mixed with the coach,
the coach labels every step, and the DT trains again on the coach laps and every round's laps.

    python -m jaxkart.experiment configs/tracks/dagger.py                # every round
    python collect.py --config configs/tracks/dagger.py:zengarden_1      # one track's round 1

Round N's episodes on a track: EPISODES laps driven by round N-1's DT (round 0:
multitrack.py's drift_shipped_frozen, the shipped DT trained on the coach laps of every
training track with its encoder frozen), the coach acting instead with probability
beta_N = 0.5 ** N at each step (DAgger's geometric schedule; round 0 is the coach's own data),
from a start perturbation of up to 15 steps, the DT asked for TARGETS_PER_METRE times the
track's length (about the coach's median return per metre and above it). The coach's action
is every step's label. Race seeds 80_000 + 1000 * (the track's index in split.TRAIN) + 100 N + i,
which no evaluation or screen uses.
Round N's model (runs/tracks/dagger_rN): round N-1's DT trained on, its encoder still frozen,
on the coach laps and every round's laps up to N, the coach's steer as its target.
"""

from configs import collect_small
from configs.tracks import collect, multitrack, split

ROUNDS = 2
EPISODES = 10
TARGETS_PER_METRE = (0.30, 0.324, 0.35)
DATA = "data/tracks_dagger"


def store(track: str, n: int) -> str:
    return f"{DATA}/r{n}/{track}"


def workdir(n: int) -> str:
    return f"{multitrack.R}/drift_shipped_frozen" if n == 0 else f"{multitrack.R}/dagger_r{n}"


def parse_round(arg: str, tracks=split.TRAIN, rounds: int | None = None) -> tuple[str, int]:
    """(track, N) from a collection argument "<track>_<N>", N from 1 (to `rounds` if given);
    ValueError saying what to give."""
    track, _, n = arg.rpartition("_")
    if (track not in tracks or not n.isdigit() or int(n) < 1
            or (rounds is not None and int(n) > rounds)):
        top = ">= 1" if rounds is None else f"1..{rounds}"
        raise ValueError(f"give <training track>_<round {top}>, not {arg!r} (training tracks: "
                         f"{', '.join(tracks)})")
    return track, int(n)


def get_config(arg="zengarden_1"):
    track, n = parse_round(arg)
    config = collect_small.get_config()
    config.track = track
    config.store = store(track, n)
    config.base_seed = 80_000 + 1000 * split.TRAIN.index(track) + 100 * n
    config.max_steps = 1500  # as the coach laps: a learner that gets stuck is cut there
    config.schedule = [dict(controller="learner", learner=f"dt:{workdir(n - 1)}",
                            beta=0.5 ** n, drift=True,
                            target_per_metre=list(TARGETS_PER_METRE), perturb_max_steps=15,
                            round=n, episodes=EPISODES)]
    return config


def train_round(n: int) -> dict:
    stores = [collect.store(t) for t in split.TRAIN] + [
        store(t, r) for r in range(1, n + 1) for t in split.TRAIN]
    return dict(name=f"dagger_r{n}", run="train", config="configs/drift.py",
                workdir=workdir(n), args=[
                    "--config.train.progress_bar=False", f"--config.data.store={','.join(stores)}",
                    f"--config.init_from={workdir(n - 1)}", *multitrack.FROZEN_SHIPPED,
                    "--config.data.action_labels=expert_steer", "--config.train.steps=600",
                    "--config.train.eval_every=200", "--config.train.checkpoint_every=100"])


def stages():
    out = []
    for n in range(1, ROUNDS + 1):
        out += [dict(name=f"dagger_{t}_r{n}", run="collect",
                     config=f"configs/tracks/dagger.py:{t}_{n}") for t in split.TRAIN]
        out.append(train_round(n))
    return out
