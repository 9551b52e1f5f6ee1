"""The ten-track DT: quick_dagger's five tracks and split.TRAIN's other five, for the tracks no
model has seen (issue 19's held-out goal; the five-track models finish none of them).

    python -m jaxkart.experiment configs/tracks/ten_dagger.py
    python collect.py --config configs/tracks/ten_dagger.py:abyss_1   # one track, round 1

BASE trains quick_dagger's round START_ROUND model on the ten tracks' 30 coach laps (collect.py's
`<track>` stores) and on every quick_dagger round's laps (its five tracks, upweighted as there),
then DAgger rounds (rounds.py) on all ten tracks from it, with quick_dagger's rounds among their
data (PLAN.prior_rounds). Race seeds of the rounds: SEED + 1000 * (the track's index in
split.TRAIN) + 100 N + i, which no evaluation, screen or other store uses. Screens (race seeds
9000+, 10 runs a track), the protocol for the picked rounds on the ten tracks and every held-out
track, and the report (results/tracks/ten_dagger). The stages begin with quick_dagger's
collections and trainings: on a machine that has lost data/, they collect its stores again, and
its committed exports stand for its trainings.
"""

from configs.tracks import quick_dagger, rounds, split

TRACKS = split.TRAIN
R = "runs/tracks/ten_dagger"
EXPORTS = "results/tracks/ten_dagger/models"
START_ROUND = 5  # quick_dagger's round whose model BASE trains on
BASE = ("t0", 1500)
# t3 trains as long as quick_dagger's q5, the round that first lapped all of its five tracks;
# t4 as long, on round 4's laps (driven by t3) as well
ROUNDS = (("t1", 1000), ("t2", 1000), ("t3", 3000), ("t4", 3000))
# t3's kart-frame variant (model.state_frame "kart"): t3's steering leans on the world heading
# (docs/environment.md, session 37), which a track never seen does not share
KART = ("k3", 2000)
# (round or model, row) pairs. Both named before any of their laps were played (no screens): t3,
# the last round trained when the protocol ran, and its kart-frame variant; no held-out or screen
# result picked them
PROTOCOL_ROUNDS = ((3, "DriftModel_10tracks"), (f"{EXPORTS}/{KART[0]}", "DriftModel_10tracks_kart"))
TRAIN_ARGS = quick_dagger.TRAIN_ARGS
PRIOR = tuple(quick_dagger.store(t, n) for n in range(1, len(quick_dagger.ROUNDS) + 1)
              for t in quick_dagger.TRACKS)
PLAN = rounds.Rounds(config="configs/tracks/ten_dagger.py", tracks=TRACKS, r=R,
                     data="data/tracks_ten_dagger", start=f"{EXPORTS}/{BASE[0]}",
                     coach_stores=rounds.coach_stores(TRACKS), rounds=ROUNDS, seed=7_000_000,
                     label="ten", upweight=quick_dagger.PLAN.upweight, exports=EXPORTS,
                     train_args=TRAIN_ARGS, prior_rounds=PRIOR)
store, workdir = PLAN.store, PLAN.workdir


def get_config(arg="abyss_1"):
    return PLAN.collect_config(arg)


def base() -> list[dict]:
    """BASE's training from quick_dagger's START_ROUND model, and its export (PLAN.start)."""
    return PLAN.base_stages(*BASE, init_from=quick_dagger.PLAN.model(START_ROUND),
                            upweighted=PRIOR)


def stages():
    quick = [s for s in quick_dagger.stages()
             if s["run"] in ("collect", "train") or s["name"].startswith("export_")]
    new = [dict(name=f"collect_{t}", run="collect", config=f"configs/tracks/collect.py:{t}")
           for t in TRACKS if t not in quick_dagger.TRACKS]
    kart = PLAN.variant_stages(3, *KART, "--config.model.state_frame=kart")
    return (quick + new + base() + PLAN.round_stages() + kart
            + PLAN.protocol_stages(PROTOCOL_ROUNDS, "results/tracks/ten_dagger"))
