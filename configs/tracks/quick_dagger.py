"""The five-track DT in one session: 30 coach laps per track, the shipped lighthouse DT trained
on them end to end, then DAgger rounds (rounds.py) from it.

    python -m jaxkart.experiment configs/tracks/quick_dagger.py
    python collect.py --config configs/tracks/quick_dagger.py:candela_city_1   # one track, round 1

Why: five_dagger.py's `d2` (lighthouse, zengarden, snowtuxpeak and fortmagma 95-100 % finished
below the AI) came at the end of 7,200 training steps over 750 coach laps and two rounds: about
five hours of this 2-core machine from nothing, more than a session, and a new machine starts
without runs/ or data/. Here the coach laps are collect.py's 30 a track (its `<track>` stores,
a fifth of `_x5`'s), BASE trains the shipped DT (multitrack.SHIPPED) on them, and the rounds
start from BASE: the DT's own states, labelled by the coach, in place of most coach laps and
of the three-stage chain. Race seeds of the rounds: SEED + 1000 * (the track's index in
split.TRAIN) + 100 N + i, which no evaluation, screen or other store uses.
Then screens (race seeds 9000+, 10 runs a track), the protocol for the rounds the screens pick
(PROTOCOL_ROUNDS) on the training tracks and every held-out track, and the report
(results/tracks/quick_dagger). Each model is exported to EXPORTS as soon as it is trained and
read from there (rounds.py), so that, committed, they carry the plan over to a new machine.
"""

from configs.tracks import five_tracks, multitrack, rounds

TRACKS = five_tracks.TRACKS  # lighthouse, zengarden, snowtuxpeak, candela_city, fortmagma
R = "runs/tracks/quick_dagger"
BASE = ("b0", 1500)  # round 0's learner: name, training steps from the shipped DT
# q1-q4 (session 35) trade candela_city and fortmagma back and forth, q4's validation loss still
# falling at its last step; q5 trains three times as long on every round's laps (session 36)
ROUNDS = (("q1", 1000), ("q2", 1000), ("q3", 1000), ("q4", 1000), ("q5", 3000))
# The rounds whose models play the protocol, (round, row) pairs, picked on the screens alone
# (session 35: q3 finished 39 of 50 screened laps, q4 38, q2 35, none of them all of fortmagma's
# and candela_city's; session 36: q5 49 of 50, all of both).
PROTOCOL_ROUNDS = ((3, "DriftModel_5tracks_quick"), (5, "DriftModel_5tracks_quick_q5"))
# 5 % of the episodes validate (the default 20 % would keep 30 of the 150 coach laps and 10 of a
# round's 50 from training; 20 validation batches are all a validation reads anyway)
TRAIN_ARGS = ("--config.data.val_fraction=0.05",)
COACH_STORES = rounds.coach_stores(TRACKS)
EXPORTS = "results/tracks/quick_dagger/models"  # committed: a new machine trains only what is not
PLAN = rounds.Rounds(config="configs/tracks/quick_dagger.py", tracks=TRACKS, r=R,
                     data="data/tracks_quick_dagger", start=f"{EXPORTS}/{BASE[0]}",
                     coach_stores=COACH_STORES, rounds=ROUNDS, seed=6_000_000, label="quick",
                     exports=EXPORTS, train_args=TRAIN_ARGS)
store, workdir = PLAN.store, PLAN.workdir


def get_config(arg="candela_city_1"):
    return PLAN.collect_config(arg)


def base() -> list[dict]:
    """BASE's training from the shipped DT on the coach stores, and its export (PLAN.start)."""
    return PLAN.base_stages(*BASE, init_from=multitrack.SHIPPED)


def stages():
    collects = [dict(name=f"collect_{t}", run="collect", config=f"configs/tracks/collect.py:{t}")
                for t in TRACKS]
    return (collects + base() + PLAN.round_stages()
            + PLAN.protocol_stages(PROTOCOL_ROUNDS,
                                   "results/tracks/quick_dagger"))
