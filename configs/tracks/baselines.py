"""The coach, the drift coach and the game AI on every race track, with the evaluation
protocol as it is (20 runs, seeds 1234+, start perturbation; the time limit from the track:
jaxkart.evaluation.protocol.time_limit), then one table and one figure over all tracks.

    python -m jaxkart.experiment configs/tracks/baselines.py
"""

from configs.tracks import split

RUNS = 20
CONTROLLERS = "coach,coach_drift,ai"


def stages():
    out = [dict(name=f"eval_{track}", run="evaluate",
                args=["--track", track, "--controllers", CONTROLLERS, "--runs", str(RUNS),
                      "--out", f"{split.EVAL_OUT}/{track}"])
           for track in split.TRAIN + split.HELD_OUT]
    return out + [dict(name="report", run="report", module="jaxkart.track_report",
                       args=["--evals", split.EVAL_OUT, "--out", split.REPORT_OUT,
                             "--train", ",".join(split.TRAIN)])]
