"""Checks done before an evaluation writes anything: the track exists, and each DT's and
planner's checkpoint loads, holds finite parameters and fits its model. Each refusal is an
EvaluationError saying what to do."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from jaxkart.evaluation.protocol import ControllerSpec, EvaluationError, Protocol


def check_track(track: str) -> None:
    """Refuses a track the game does not have, listing the valid ones (from the game's assets:
    no game is started)."""
    from jaxkart import env, game

    try:
        tracks = env.list_tracks()
    except game.GameSetupError as e:
        raise EvaluationError(str(e)) from None
    if track not in tracks:
        raise EvaluationError(f"unknown track {track!r}; valid tracks: {', '.join(tracks)}")


def checkpoint_step(workdir: Path, which: str) -> int | None:
    """The step of a workdir's newest "best" or "latest" checkpoint (None: none saved)."""
    directory = workdir / ("best" if which == "best" else "checkpoints")
    steps = [int(p.name) for p in directory.iterdir() if p.name.isdigit()] \
        if directory.is_dir() else []
    return max(steps) if steps else None


def _load_checked(spec: ControllerSpec, task: str, described: str, config_file: str):
    """A controller's checkpoint loaded and checked (a workdir, a checkpoint of `task`, finite
    parameters); returns (config, variables, hint). Raises EvaluationError saying what to do."""
    hint = (f"to fix: train one (python train.py --config {config_file} --workdir "
            f"{spec.workdir}), point {spec.kind}:<workdir> at a {described} training workdir"
            + (" or try @latest" if spec.which == "best" else ""))
    if not Path(spec.workdir).is_dir():
        raise EvaluationError(f"controller {spec.name!r}: no training workdir {spec.workdir}; "
                              f"{hint}")
    try:
        from jaxkart import checkpoints
    except ImportError as e:
        raise EvaluationError(f"controller {spec.name!r}: {spec.kind} controllers need JAX "
                              f"({e})") from None
    try:
        config, variables = checkpoints.load_for_inference(spec.workdir, spec.which)
    except checkpoints.CheckpointError as e:
        raise EvaluationError(f"controller {spec.name!r}: {str(e).rstrip('?.')}; {hint}"
                              ) from None
    if config.task != task:
        article = "an" if described[0] in "aeiou" else "a"
        raise EvaluationError(f"controller {spec.name!r}: {spec.workdir} holds a "
                              f"{config.task!r} model, not {article} {described}; {hint}")
    _check_finite(spec, variables, hint)
    return config, variables, hint


def _traced(spec: ControllerSpec, hint: str, trace) -> ControllerSpec:
    """Runs `trace()` (an eval_shape of the model on its checkpoint); returns the spec completed
    with the image shape and the checkpoint step, or raises one line if the model does not fit.
    """
    try:
        model_config = trace()
    except Exception as e:  # noqa: BLE001 - flax raises many kinds; report one line
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:300]
        raise EvaluationError(f"controller {spec.name!r}: the checkpoint in {spec.workdir} "
                              f"does not fit its model ({first}); {hint}") from None
    return replace(spec, image_shape=tuple(int(x) for x in model_config.image_shape),
                   checkpoint_step=checkpoint_step(Path(spec.workdir), spec.which))


def check_dt(spec: ControllerSpec, protocol: Protocol) -> ControllerSpec:
    """Loads a DT's checkpoint and checks the model runs on it; returns the spec completed
    (image shape, checkpoint step). Raises EvaluationError saying what to do."""
    config, variables, hint = _load_checked(spec, "dt", "Decision Transformer",
                                            "configs/full.py")
    model_config = config.model
    if int(model_config.max_timestep) < protocol.max_steps:
        raise EvaluationError(
            f"controller {spec.name!r}: the model's max_timestep {model_config.max_timestep} "
            f"is below --max_steps {protocol.max_steps}; evaluate with a shorter time limit")
    if spec.drift_from == "aim" and not model_config.aim_head:
        raise EvaluationError(
            f"controller {spec.name!r}: #drift_from_aim=1 needs a DT with an aim head; "
            f"{spec.workdir} has none (train one with --config.model.aim_head=True)")

    def trace():
        _check_model_runs(model_config, variables)
        return model_config

    return _traced(spec, hint, trace)


def check_planner(spec: ControllerSpec, protocol: Protocol) -> ControllerSpec:
    """Loads a planner's checkpoint and checks the model runs on it; returns the spec completed
    (image shape, checkpoint step). Raises EvaluationError saying what to do."""
    del protocol  # the planner has no time limit of its own
    config, variables, hint = _load_checked(spec, "planner", "aim-point planner",
                                            "configs/planner.py")

    def trace():
        import jax

        from jaxkart import planner

        images = jax.numpy.zeros((1, *config.model.image_shape), jax.numpy.uint8)
        jax.eval_shape(lambda v: planner.predict_aim(v, images, config=config.model),
                       variables)
        return config.model

    return _traced(spec, hint, trace)


# The checks of each kind of controller that loads a checkpoint.
CHECKS = {"dt": check_dt, "planner": check_planner}


def check_controllers(specs: list[ControllerSpec], protocol: Protocol) -> list[ControllerSpec]:
    """Every spec checked (DTs and planners completed with their image shape and step)."""
    return [CHECKS[s.kind](s, protocol) if s.kind in CHECKS else s for s in specs]


def _check_finite(spec: ControllerSpec, variables, hint: str) -> None:
    """Refuses a checkpoint holding NaN or inf parameters (a run that diverged)."""
    from jaxkart import checkpoints

    bad, total = checkpoints.nonfinite_leaves(variables)
    if bad:
        raise EvaluationError(
            f"controller {spec.name!r}: the {spec.which} checkpoint in {spec.workdir} holds "
            f"non-finite parameters ({len(bad)} of {total} arrays, e.g. {bad[0]}): its training "
            f"diverged; {hint}")


def _check_model_runs(model_config, variables) -> None:
    """Traces (does not compile) the model on a one-step batch with images, as the policy."""
    import jax

    from jaxkart import models

    batch = models.dummy_batch(model_config, 1, 1)
    batch.pop("image_embeddings", None)
    batch["images"] = jax.numpy.zeros((1, 1, *model_config.image_shape), jax.numpy.uint8)
    model = models.DecisionTransformer(model_config)
    jax.eval_shape(lambda v: model.apply(v, batch, train=False), variables)
