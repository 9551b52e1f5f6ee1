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
the training tracks (race seeds 9000+, 10 runs); the RGB model the screens pick (PROTOCOL_ROUNDS)
plays the protocol on them and on every held-out track, then the report
(results/tracks/five_dagger).
"""

from configs.tracks import five_tracks, rounds

TRACKS = five_tracks.TRACKS
R = "runs/tracks/five_dagger"
ROUNDS = (("d1", 1000), ("d2", 1000), ("d3", 1000))  # each round's model: name, training steps
GRAY_ROUNDS = 2  # rounds 1..GRAY_ROUNDS train a grayscale twin too
# The round whose RGB model plays the protocol, picked on the screens alone (session 34: d2
# finished 46 of 50 screened laps, d3 45, with d3 slower on zengarden and candela_city).
PROTOCOL_ROUNDS = ((2, "DriftModel_5tracks_dagger"),)  # (round, row) pairs
GROUPS = (("mixed", 5), ("alone", 5))  # laps per track and round: mixed with the coach, alone
PLAN = rounds.Rounds(config="configs/tracks/five_dagger.py", tracks=TRACKS, r=R,
                     data="data/tracks_five_dagger",
                     start=f"{five_tracks.R}/{five_tracks.STAGES[-1][0]}",  # round 0's learner
                     coach_stores=rounds.coach_stores(TRACKS, "_x5"), rounds=ROUNDS,
                     seed=5_000_000, label="5tracks", groups=GROUPS, upweight=3,
                     gray_rounds=GRAY_ROUNDS)
store, workdir = PLAN.store, PLAN.workdir


def get_config(arg="candela_city_1"):
    return PLAN.collect_config(arg)


def stages():
    return ([s for s in five_tracks.stages() if s["run"] in ("collect", "train")]
            + PLAN.round_stages()
            + PLAN.protocol_stages(PROTOCOL_ROUNDS,
                                   "results/tracks/five_dagger"))
