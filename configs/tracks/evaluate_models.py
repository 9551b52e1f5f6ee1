"""The multi-track DriftModels (configs/tracks/multitrack.py) on every race track, beside the
coaches and the AI in the same per-track evaluations (configs/tracks/baselines.py's: a rerun
plays only the new rows), then the report.

    python -m jaxkart.experiment configs/tracks/evaluate_models.py

The target return of a track comes from its length (`#target_per_metre`), the one thing known
of a track no model has seen: TARGET_PER_METRE is the shipped lighthouse DT's 285 over
lighthouse's 880 m lap.
"""

from configs.tracks import baselines

TARGET_PER_METRE = 0.324
MODELS = [f"DriftModel_rgb=dt:runs/tracks/drift#target_per_metre={TARGET_PER_METRE}",
          f"DriftModel_gray=dt:runs/tracks/drift_gray#target_per_metre={TARGET_PER_METRE}"]


def stages():
    out = []
    for stage in baselines.stages():
        if stage["run"] == "evaluate":
            args = list(stage["args"])
            i = args.index("--controllers") + 1
            args[i] = ",".join([args[i], *MODELS])
            stage = dict(stage, args=args)
        out.append(stage)
    return out


