"""One DT for several training tracks, trained end to end on 150 coach laps per track: the
recipe that made zengarden drive alone (configs/tracks/volume.py), grown track by track.

    python -m jaxkart.experiment configs/tracks/end_to_end.py

TRACKS are the first of split.TRAIN (a subset of the training tracks; the held-out ones are
never collected, tuned or screened on). Each gets collect.py's `<track>_x5` store: 150 laps of
the same drift and noise mix, race seeds no evaluation uses. The DT starts from volume.py's
zengarden model (the shipped lighthouse DT trained end to end on zengarden; its two stages are
included, so the command runs from nothing) and trains on every track's store at once, the
coach's steer as labels, in STAGES. Then a screen on race seeds 9000+ (10 runs a track) and
the protocol as it is (20 runs, seeds 1234+, beside the coaches and the AI, one evaluation per track),
after the screen; then the protocol on the held-out tracks, shortest lap first; then one table
and figure over the tracks.
"""

from configs.tracks import collect, evaluate_models, split, volume

TRACKS = split.TRAIN[:3]  # lighthouse, zengarden, snowtuxpeak
# The held-out tracks by lap length, shortest first (results/tracks.md): olivermath, minigolf,
# snowmountain, mines, ... (a held-out evaluation costs about the lap's length).
HELD_OUT = ("olivermath", "minigolf", "snowmountain", "mines", "xr591", "cornfield_crossing",
            "gran_paradiso_island", "stk_enterprise", "ravenbridge_mansion", "volcano_island",
            "black_forest")
STORES = ",".join(collect.store(f"{t}_x5") for t in TRACKS)
R = "runs/tracks/end_to_end"
NAME = f"DriftModel_{len(TRACKS)}tracks"
TARGET = f"#target_per_metre={evaluate_models.TARGET_PER_METRE}"
# Each stage trains on from the one before (a new cosine schedule); the screen plays each, the
# protocol the last. Session 16: after "dt" (1,200 steps) the DT lapped lighthouse 10 of 10
# screened, zengarden 6 and snowtuxpeak 1, each stuck at one place, its validation loss
# still falling; so 1,500 more.
STAGES = (("dt", 1200), ("dt2", 1500))


def _volume(name: str) -> dict:
    [stage] = [s for s in volume.stages() if s["name"] == name]
    return stage


def _evaluate(name: str, track: str, controllers: str, runs: int, out: str, *extra) -> dict:
    return dict(name=name, run="evaluate",
                args=["--controllers", controllers, "--track", track, "--runs", str(runs),
                      "--out", out, *extra])


def stages():
    model = f"{NAME}=dt:{R}/{STAGES[-1][0]}{TARGET}"
    baselines = "coach,coach_drift,ai"
    out = [_volume(f"collect_{volume.TRACK}_x5"), _volume("end_to_end")]
    out += [dict(name=f"collect_{t}_x5", run="collect", config=f"configs/tracks/collect.py:{t}_x5")
            for t in TRACKS if t != volume.TRACK]
    init = f"{volume.R}/end_to_end"
    for stage, steps in STAGES:
        out.append(volume.train(stage, *volume.END_TO_END, f"--config.train.steps={steps}",
                                "--config.train.eval_every=300",
                                "--config.train.checkpoint_every=100", workdir=f"{R}/{stage}",
                                store=STORES, init_from=init))
        init = f"{R}/{stage}"
    screened = ",".join(f"{NAME}_{stage}=dt:{R}/{stage}{TARGET}" for stage, _ in STAGES)
    out += [_evaluate(f"screen_{t}", t, f"{baselines},{screened}", 10, f"{R}/screen/{t}",
                      "--base_seed", "9000") for t in TRACKS]
    out += [_evaluate(f"eval_{t}", t, f"{baselines},{model}", 20, f"{R}/eval/{t}")
            for t in TRACKS]
    # Tracks it never saw: the protocol alone (no screen: nothing is chosen on them).
    out += [_evaluate(f"heldout_{t}", t, f"{baselines},{model}", 20, f"{R}/eval/{t}")
            for t in HELD_OUT]
    return out + [dict(name="report", run="report", module="jaxkart.track_report",
                       args=["--evals", f"{R}/eval", "--out", "results/tracks/end_to_end",
                             "--train", ",".join(TRACKS)])]
