"""Checkpoints of a training run (Orbax), and loading the trained model for inference.

A workdir holds::

    <workdir>/
      config.json          the run's config; a rerun must match it (see `check_workdir`)
      checkpoints/<step>/  the last N: state (params, batch_stats, opt_state, step, rng),
                           data (the grain iterator's state), config, progress (best val loss)
      best/<step>/         the one with the lowest validation loss: variables, config

Orbax writes each step under a temporary name and renames it when complete, so a run killed
at any point leaves only whole checkpoints; the rerun resumes from the latest.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from jaxkart import fileio

CONFIG_FILE = "config.json"
LATEST_DIR = "checkpoints"
BEST_DIR = "best"
FORMAT_VERSION = 1
VAL_LOSS = "val/loss"

# Fields a rerun may change and still resume: they change how the run is watched or fed, or
# (train.steps) how long it goes on, never what an already taken step computed.
RESUMABLE_CHANGES = ("train.steps", "train.log_every", "train.progress_bar",
                     "data.num_workers", "data.prefetch_buffer_size", "train.plot_every",
                     "model.conv_impl", "model.attention_block")  # the same parameters and
# results up to float rounding


class CheckpointError(RuntimeError):
    """A workdir or checkpoint that cannot be used as asked (a clear, one-line reason)."""


# ----------------------------------------------------------------------------------------------
# Config <-> JSON.

def config_to_dict(config: ml_collections.ConfigDict) -> dict:
    """The config as plain JSON types (tuples become lists)."""
    return json.loads(config.to_json(sort_keys=True))


def _tuples(value):
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return value


def config_from_dict(data: Mapping) -> ml_collections.ConfigDict:
    """Inverse of config_to_dict (lists become tuples again, as config files write them)."""
    return ml_collections.ConfigDict(_tuples(dict(data)))


def _flatten(data: Mapping, prefix: str = "") -> dict:
    flat = {}
    for key, value in data.items():
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def config_differences(old: Mapping, new: Mapping, ignore: Iterable[str] = ()) -> list[str]:
    """Dotted names of the fields that differ between two config dicts."""
    old, new = _flatten(old), _flatten(new)
    ignore = set(ignore)
    return sorted(k for k in old.keys() | new.keys()
                  if k not in ignore and old.get(k, "<absent>") != new.get(k, "<absent>"))


def check_workdir(workdir: str | os.PathLike, config: ml_collections.ConfigDict) -> bool:
    """Checks that `workdir` can take `config`, writing nothing; True if it holds a run to resume.

    A missing or empty directory starts a new run. One holding config.json resumes only if the
    config matches (apart from RESUMABLE_CHANGES); anything else is refused.
    """
    workdir = Path(workdir)
    config_file = workdir / CONFIG_FILE
    if config_file.exists():
        try:
            old = json.loads(config_file.read_text())
        except ValueError as e:
            raise CheckpointError(
                f"{config_file} is not valid JSON ({e}); not touching {workdir}") from None
        new = config_to_dict(config)
        differences = config_differences(old, new, RESUMABLE_CHANGES)
        if differences:
            old_flat, new_flat = _flatten(old), _flatten(new)
            shown = ", ".join(f"{k}: {old_flat.get(k, '<absent>')!r} -> "
                              f"{new_flat.get(k, '<absent>')!r}" for k in differences[:4])
            more = f" and {len(differences) - 4} more" if len(differences) > 4 else ""
            raise CheckpointError(
                f"workdir {workdir} holds a run with a different config ({shown}{more}); "
                f"rerun with that config to resume, or use another workdir")
        return True
    if workdir.exists() and not workdir.is_dir():
        raise CheckpointError(f"workdir {workdir} exists and is not a directory")
    if workdir.exists() and any(workdir.iterdir()):
        raise CheckpointError(f"workdir {workdir} is not empty and holds no {CONFIG_FILE}; "
                              f"refusing to write into it")
    return False


def init_workdir(workdir: str | os.PathLike, config: ml_collections.ConfigDict) -> None:
    """Creates `workdir` and writes (or updates, for RESUMABLE_CHANGES) its config.json.

    Call `check_workdir` first."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    config_file = workdir / CONFIG_FILE
    new = config_to_dict(config)
    if not config_file.exists() or json.loads(config_file.read_text()) != new:
        _write_json(config_file, new)


def _write_json(path: Path, data) -> None:
    fileio.write_json(path, data, sort_keys=True)


# ----------------------------------------------------------------------------------------------
# Saving and restoring a run.

def abstract_like(tree: Any, sharding: jax.sharding.Sharding | None = None) -> Any:
    """ShapeDtypeStructs to restore a checkpoint into, placed by `sharding` (default: the
    arrays' own shardings)."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(
        x.shape, x.dtype, sharding=sharding or getattr(x, "sharding", None)), tree)


def has_checkpoint(workdir: str | os.PathLike) -> bool:
    """Whether `workdir` holds a finished full checkpoint (orbax names them by step)."""
    directory = Path(workdir) / LATEST_DIR
    return directory.is_dir() and any(p.name.isdigit() for p in directory.iterdir())


class Checkpoints:
    """The last `max_to_keep` full checkpoints of a run, and its best one by validation loss."""

    def __init__(self, workdir: str | os.PathLike, max_to_keep: int = 3):
        workdir = Path(workdir).absolute()
        self.latest = ocp.CheckpointManager(
            workdir / LATEST_DIR,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                                 cleanup_tmp_directories=True))
        self.best = ocp.CheckpointManager(
            workdir / BEST_DIR,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1, create=True, best_fn=lambda m: m[VAL_LOSS], best_mode="min",
                cleanup_tmp_directories=True))

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def best_val_loss(self) -> float:
        """The validation loss of the best checkpoint so far (inf if none)."""
        step = self.best.best_step()
        if step is None:
            return float("inf")
        return float(self.best.metrics(step)[VAL_LOSS])

    def save(self, step: int, state: Any, data_state: Mapping, config, progress: Mapping) -> None:
        """Saves the full training state (asynchronously; `wait` before reading it back)."""
        if step in self.latest.all_steps():
            return
        self.latest.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(dict(data_state)),
            config=ocp.args.JsonSave(config_to_dict(config)),
            progress=ocp.args.JsonSave({"format_version": FORMAT_VERSION, **progress})))

    def save_best(self, step: int, variables: Mapping, config, val_loss: float) -> None:
        """Saves the model variables as the best so far (the caller checks it improved)."""
        if step in self.best.all_steps():
            return  # a resumed run re-evaluating a step already saved
        self.best.save(step, args=ocp.args.Composite(
            variables=ocp.args.StandardSave(dict(variables)),
            config=ocp.args.JsonSave(config_to_dict(config)),
            progress=ocp.args.JsonSave({"format_version": FORMAT_VERSION, VAL_LOSS: val_loss})),
            metrics={VAL_LOSS: float(val_loss)})

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, dict, dict]:
        """(state, data iterator state, progress) of `step` (default: the latest)."""
        step = self.latest.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.latest.directory}")
        try:
            restored = self.latest.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state),
                data=ocp.args.JsonRestore(), progress=ocp.args.JsonRestore()))
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(f"checkpoint {self.latest.directory}/{step} does not fit this "
                                  f"model ({_first_line(e)})") from None
        return restored.state, restored.data, restored.progress

    def wait(self) -> None:
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def close(self) -> None:
        self.latest.close()
        self.best.close()


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0][:300] if text else type(error).__name__


# ----------------------------------------------------------------------------------------------
# Inference side.

def _local_target(metadata_tree: Any) -> Any:
    """A restore target on this host's first device, whatever devices the checkpoint came from."""
    device = jax.local_devices()[0]
    sharding = jax.sharding.SingleDeviceSharding(device)

    def leaf(meta):
        if meta is None:
            return None
        return jax.ShapeDtypeStruct(tuple(meta.shape), np.dtype(meta.dtype), sharding=sharding)

    return jax.tree.map(leaf, metadata_tree,
                        is_leaf=lambda x: x is None or hasattr(x, "shape"))


def load_for_inference(workdir: str | os.PathLike,
                       which: str = "best") -> tuple[ml_collections.ConfigDict, dict]:
    """(config, variables) of a run's best (lowest validation loss) or latest checkpoint.

    `variables` is {"params": ..., "batch_stats": ...}, placed on the first local device, ready
    for `model.apply(variables, ..., train=False)`. A DT trained on a frozen encoder's cached
    embeddings has that encoder put back under "encoder" in both, as the policy needs it.
    """
    workdir = Path(workdir)
    if which not in ("best", "latest"):
        raise CheckpointError(f"which must be 'best' or 'latest', not {which!r}")
    directory = (workdir / (BEST_DIR if which == "best" else LATEST_DIR)).absolute()
    if not directory.is_dir():
        raise CheckpointError(f"no {which} checkpoint in {workdir} (no {directory.name}/ "
                              f"directory): is it a training workdir?")
    item = "variables" if which == "best" else "state"
    handlers = {item: ocp.StandardCheckpointHandler(), "config": ocp.JsonCheckpointHandler(),
                "progress": ocp.JsonCheckpointHandler()}
    if which == "latest":
        handlers["data"] = ocp.JsonCheckpointHandler()
    manager = ocp.CheckpointManager(directory, item_handlers=handlers,
                                    options=ocp.CheckpointManagerOptions(
        create=False,
        best_fn=(lambda m: m[VAL_LOSS]) if which == "best" else None, best_mode="min"))
    try:
        step = manager.best_step() if which == "best" else manager.latest_step()
        if step is None:
            raise CheckpointError(f"no {which} checkpoint in {directory} yet")
        try:
            metadata = manager.item_metadata(step)
            tree = metadata[item]
            tree = getattr(tree, "tree", tree)
            target = _local_target(tree)
            restored = manager.restore(step, args=ocp.args.Composite(**{
                item: ocp.args.StandardRestore(target),
                "config": ocp.args.JsonRestore(), "progress": ocp.args.JsonRestore()}))
        except CheckpointError:
            raise
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds; report one line
            raise CheckpointError(f"checkpoint {directory}/{step} cannot be read as a jaxkart "
                                  f"checkpoint ({_first_line(e)})") from None
    finally:
        manager.close()
    version = (restored.progress or {}).get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {directory}/{step} has format version {version}, "
                              f"this code reads {FORMAT_VERSION}")
    config = config_from_dict(restored.config)
    tree = restored[item]
    where = f"checkpoint {directory}/{step}"
    if which == "latest":  # {"state": TrainState fields, "encoder": frozen encoder or None}
        state, encoder = tree["state"], tree.get("encoder")
        variables = {"params": dict(state["params"]), "batch_stats": dict(state["batch_stats"])}
        if encoder:
            variables["params"]["encoder"] = encoder["params"]
            variables["batch_stats"]["encoder"] = encoder["batch_stats"]
    else:
        variables = {k: v for k, v in tree.items() if v is not None}
    require_same_structure(expected_variables(config), variables, where)
    return config, variables


def expected_variables(config: ml_collections.ConfigDict) -> Any:
    """Shapes of the variables a policy applies for `config` (a frozen encoder included)."""
    from jaxkart import models  # here: checkpoints itself needs no model

    model_config = ml_collections.ConfigDict(config.model)
    rng = jax.random.PRNGKey(0)
    if config.get("task", "dt") == "autoencoder":
        return jax.eval_shape(lambda r: models.init_autoencoder_variables(model_config, r), rng)
    if config.get("task", "dt") == "planner":
        from jaxkart import planner

        return jax.eval_shape(lambda r: planner.init_planner_variables(model_config, r), rng)
    model_config.frozen_encoder = False  # the inference variables carry the encoder either way
    return jax.eval_shape(lambda r: models.init_variables(model_config, r), rng)


def require_same_structure(expected: Any, loaded: Any, what: str) -> None:
    """Raises CheckpointError naming the first few leaves whose path or shape differ."""
    flat_expected = {jax.tree_util.keystr(p): np.shape(v)
                     for p, v in jax.tree_util.tree_flatten_with_path(expected)[0]}
    flat_loaded = {jax.tree_util.keystr(p): np.shape(v)
                   for p, v in jax.tree_util.tree_flatten_with_path(loaded)[0]}
    problems = []
    for key in sorted(flat_expected.keys() | flat_loaded.keys()):
        if key not in flat_loaded:
            problems.append(f"{key} missing")
        elif key not in flat_expected:
            problems.append(f"{key} unexpected")
        elif flat_expected[key] != flat_loaded[key]:
            problems.append(f"{key} has shape {flat_loaded[key]}, expected {flat_expected[key]}")
    if problems:
        more = f" and {len(problems) - 3} more" if len(problems) > 3 else ""
        raise CheckpointError(f"{what} does not fit the model: {'; '.join(problems[:3])}{more}")
