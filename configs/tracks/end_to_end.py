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
R = "runs/tracks/end_to_end"
TARGET = f"#target_per_metre={evaluate_models.TARGET_PER_METRE}"
# Each stage trains on from the one before (a new cosine schedule); the screen plays each, the
# protocol the last. Session 16: after "dt" (1,200 steps) the DT lapped lighthouse 10 of 10
# screened, zengarden 6 and snowtuxpeak 1, each stuck at one place, its validation loss
# still falling; so 1,500 more.
STAGES = (("dt", 1200), ("dt2", 1500))


def _volume(name: str) -> dict:
    [stage] = [s for s in volume.stages() if s["name"] == name]
    return stage


def evaluate_stage(name: str, track: str, controllers: str, runs: int, out: str,
                   *extra) -> dict:
    return dict(name=name, run="evaluate",
                args=["--controllers", controllers, "--track", track, "--runs", str(runs),
                      "--out", out, *extra])


def plan(tracks, stages_, r, init, tag="", include=None) -> list[dict]:
    """Collect `tracks`' stores, train `stages_` on all of them (the first from `init`), screen
    every stage, then the protocol on the training tracks and on HELD_OUT, and the report to
    results/tracks/<basename of r>. `tag` ends every stage name but the collections', so that
    two plans can share one experiment file; `include` (stage names) the collections to skip
    (already in that file)."""
    name = f"DriftModel_{len(tracks)}tracks"
    stores = ",".join(collect.store(f"{t}_x5") for t in tracks)
    model = f"{name}=dt:{r}/{stages_[-1][0]}{TARGET}"
    baselines = "coach,coach_drift,ai"
    out = [dict(name=f"collect_{t}_x5", run="collect", config=f"configs/tracks/collect.py:{t}_x5")
           for t in tracks if f"collect_{t}_x5" not in (include or ())]
    for stage, steps in stages_:
        out.append(volume.train(stage, *volume.END_TO_END, f"--config.train.steps={steps}",
                                "--config.train.eval_every=300",
                                "--config.train.checkpoint_every=100", workdir=f"{r}/{stage}",
                                store=stores, init_from=init))
        init = f"{r}/{stage}"
    screened = ",".join(f"{name}_{stage}=dt:{r}/{stage}{TARGET}" for stage, _ in stages_)
    out += [evaluate_stage(f"screen{tag}_{t}", t, f"{baselines},{screened}", 10, f"{r}/screen/{t}",
                      "--base_seed", "9000") for t in tracks]
    out += [evaluate_stage(f"eval{tag}_{t}", t, f"{baselines},{model}", 20, f"{r}/eval/{t}")
            for t in tracks]
    # Tracks it never saw: the protocol alone (no screen: nothing is chosen on them).
    out += [evaluate_stage(f"heldout{tag}_{t}", t, f"{baselines},{model}", 20, f"{r}/eval/{t}")
            for t in HELD_OUT]
    return out + [dict(name=f"report{tag}", run="report", module="jaxkart.track_report",
                       args=["--evals", f"{r}/eval", "--out",
                             f"results/tracks/{r.rsplit('/', 1)[-1]}",
                             "--train", ",".join(tracks)])]


def training() -> list[dict]:
    """What the DT of this file needs before its screens: its stores and its stages."""
    return [s for s in stages() if s["run"] in ("collect", "train")]


def stages():
    first = [_volume(f"collect_{volume.TRACK}_x5"), _volume("end_to_end")]
    return first + plan(TRACKS, STAGES, R, f"{volume.R}/end_to_end",
                        include=[s["name"] for s in first])
