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
# The shipped lighthouse DT fine-tuned on the 10 training tracks (configs/tracks/multitrack.py's
# drift_shipped*): the DT on the tracks' own frozen encoder did not drive (docs/environment.md).
MODELS = [f"DriftModel_rgb=dt:runs/tracks/drift_shipped#target_per_metre={TARGET_PER_METRE}",
          f"DriftModel_gray=dt:runs/tracks/drift_shipped_gray#target_per_metre={TARGET_PER_METRE}"]


def _with(stage: dict, models: list[str], prefix: str) -> dict:
    args = list(stage["args"])
    i = args.index("--controllers") + 1
    args[i] = ",".join([args[i], *models])
    return dict(stage, name=stage["name"].replace("eval_", prefix, 1), args=args)


def stages():
    """Per track first the RGB model's rows (beside the coaches and the AI), then the grayscale
    model's added to the same evaluation (a rerun plays only new rows, and its table holds all
    five), then the report: the RGB rows can be read while the grayscale model still trains."""
    evals = [s for s in baselines.stages() if s["run"] == "evaluate"]
    rest = [s for s in baselines.stages() if s["run"] != "evaluate"]
    return ([_with(s, MODELS[:1], "eval_rgb_") for s in evals]
            + [_with(s, MODELS, "eval_") for s in evals] + rest)
