"""The three-track DT of configs/tracks/end_to_end.py, trained on from its last stage with
two more training tracks (candela_city and fortmagma, the next of split.TRAIN), on all five
stores at once.

    python -m jaxkart.experiment configs/tracks/five_tracks.py

The command runs from nothing: end_to_end.py's collections and training stages are included
(not its screens or evaluations), then the two new tracks' `<track>_x5` stores (150 coach laps
each), the stage below, a screen on race seeds 9000+ (10 runs a track), the protocol (20 runs,
seeds 1234+, beside the coaches and the AI) on the five training tracks and on every held-out
track, and the report (results/tracks/five_tracks).
"""

from configs.tracks import end_to_end, split

TRACKS = split.TRAIN[:5]  # lighthouse, zengarden, snowtuxpeak, candela_city, fortmagma
R = "runs/tracks/five_tracks"
# Session 16's dt2 was still improving on snowtuxpeak (validation loss falling, 3 of 10
# screened laps): 1,500 steps on from it, now over five stores.
STAGES = (("dt5", 1500),)
INIT = f"{end_to_end.R}/{end_to_end.STAGES[-1][0]}"


def stages():
    before = end_to_end.training()
    return before + end_to_end.plan(TRACKS, STAGES, R, INIT, tag="5",
                                    include=[s["name"] for s in before])
