"""Checkpoints of a training run (Orbax), and loading the trained model for inference.

A workdir holds::

    <workdir>/
      config.json          the run's config; a rerun must match it (see `check_workdir`)
      checkpoints/<step>/  the last N: state (params, batch_stats, opt_state, step, rng),
                           data (the grain iterator's state), config, progress (best val loss)
      best/<step>/         the one with the lowest validation loss: variables, config

Orbax writes each step under a temporary name and renames it when complete, so a run killed
at any point leaves only whole checkpoints; the rerun resumes from the latest. Once a step is
complete, `files.json` beside its items records every file's size and CRC-32, so a file damaged
later is found before Orbax reads it: resuming skips a damaged checkpoint for the newest intact
one, moving it aside to `<step>.corrupt` (never deleting it) and saying so in one line.

With several training processes (`jaxkart.distributed`) every one calls every save and restore
(Orbax writes one checkpoint for all); files.json, config.json and the moves aside are process
0's, the others waiting for them where they read what it writes.
"""

from __future__ import annotations

import gc
import json
import logging
import os
import sys
import threading
import zlib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from jaxkart import distributed, fileio

CONFIG_FILE = "config.json"
LATEST_DIR = "checkpoints"
BEST_DIR = "best"
FILES_MANIFEST = "files.json"  # in each finished step directory: {path: [size, crc32]}
CORRUPT_SUFFIX = ".corrupt"  # a damaged step directory is renamed <step>.corrupt[.N]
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


class DamagedCheckpointError(CheckpointError):
    """A checkpoint whose files cannot be read back as they were written."""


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


# ----------------------------------------------------------------------------------------------
# Old configs: the one upgrade point.

# Fields whose absence from a config (saved before the field existed) means something other
# than today's default: `upgrade_config` sets the old meaning, so an old run computes what it
# trained with. Every other missing field meant its default (see configs/default.py).
OLD_MEANINGS = {
    # Before conv_impl (commit 5b31906) the convolutions were flax's nn.Conv and
    # nn.ConvTranspose, which "xla" is (the default "fast": the same parameters, results
    # equal up to float rounding).
    "model.conv_impl": "xla",
    # Before attention_block (commit 1d44f93) attention was one masked einsum (0); the default
    # 300 is the blocked kernel, equal up to float rounding.
    "model.attention_block": 0,
}


def upgrade_config(config: ml_collections.ConfigDict | Mapping) -> ml_collections.ConfigDict:
    """`config` (a ConfigDict, or its dict as config.json holds it) completed to a config of
    today's code: every field of configs/default.py that it lacks is added, with its
    OLD_MEANINGS value if it has one, else the default's. The fields it has, unknown ones
    included, are kept as they are; a complete config comes back equal.

    The one place old configs are made whole: loading one from a checkpoint or a workdir and
    starting training go through it, so the code reads every field directly.
    """
    from configs import default  # here: the default config builds on jaxkart.models

    data = config if isinstance(config, Mapping) else config_to_dict(config)
    return config_from_dict(_with_missing(data, config_to_dict(default.get_config())))


def _with_missing(data: Mapping, defaults: Mapping, prefix: str = "") -> dict:
    """`data` with the fields of `defaults` it lacks (OLD_MEANINGS first), at every level."""
    out = dict(data)
    for key, value in defaults.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            if key not in out:
                out[key] = _with_missing({}, value, f"{name}.")
            elif isinstance(out[key], Mapping):
                out[key] = _with_missing(out[key], value, f"{name}.")
        elif key not in out:
            out[key] = OLD_MEANINGS.get(name, value)
    return out


# ----------------------------------------------------------------------------------------------
# Workdirs.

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
    config matches (apart from RESUMABLE_CHANGES); anything else is refused. The stored config
    is compared as `upgrade_config` completes it (a field added since means its old value);
    `config` should be upgraded already, as training does.
    """
    workdir = Path(workdir)
    config_file = workdir / CONFIG_FILE
    if config_file.exists():
        try:
            old = json.loads(config_file.read_text())
        except ValueError as e:
            raise CheckpointError(
                f"{config_file} is not valid JSON ({e}); not touching {workdir}") from None
        old, new = config_to_dict(upgrade_config(old)), config_to_dict(config)
        differences = config_differences(old, new, RESUMABLE_CHANGES)
        if differences:
            old_flat, new_flat = _flatten(old), _flatten(new)
            shown = ", ".join(f"{k}: {old_flat.get(k, '<absent>')!r} -> "
                              f"{new_flat.get(k, '<absent>')!r}" for k in differences[:4])
            more = f" and {len(differences) - 4} more" if len(differences) > 4 else ""
            if not has_any_checkpoint(workdir):
                # A run that stopped before its first checkpoint (bad data, a non-finite loss):
                # nothing trained is lost, so the corrected config starts it over.
                logging.warning("workdir %s holds no checkpoint yet: starting it over with the "
                                "new config (%s%s)", workdir, shown, more)
                return False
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


def has_any_checkpoint(workdir: str | os.PathLike) -> bool:
    """Whether `workdir` holds anything trained: a full or best checkpoint, or one moved aside."""
    def trained(name: str) -> bool:
        step, _, rest = name.partition(".")
        return step.isdigit() and (not rest or f".{rest}".startswith(CORRUPT_SUFFIX))

    return any((Path(workdir) / name).is_dir()
               and any(trained(p.name) for p in (Path(workdir) / name).iterdir())
               for name in (LATEST_DIR, BEST_DIR))


# ----------------------------------------------------------------------------------------------
# Finding damage without Orbax: sizes and CRC-32 of every file of a finished step.

def _crc32(path: Path) -> int:
    crc = 0
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            crc = zlib.crc32(chunk, crc)
    return crc


def write_files_manifest(step_dir: str | os.PathLike) -> None:
    """Records the size and CRC-32 of every file of a finished step directory (atomically)."""
    step_dir = Path(step_dir)
    files = {str(p.relative_to(step_dir)): [p.stat().st_size, _crc32(p)]
             for p in sorted(step_dir.rglob("*"))
             if p.is_file() and p.name != FILES_MANIFEST and ".tmp" not in p.name}
    fileio.write_json(step_dir / FILES_MANIFEST, {"format_version": FORMAT_VERSION,
                                                  "files": files}, sort_keys=True)


def _json_damage(path: Path) -> str | None:
    try:
        json.loads(path.read_text())
    except FileNotFoundError:
        return f"{path.name} is missing"
    except (OSError, ValueError) as e:
        return f"{path.name} cannot be read ({_first_line(e)[:80]})"
    return None


def checkpoint_damage(step_dir: str | os.PathLike, items: Iterable[str] = ()) -> str | None:
    """Why the finished step directory `step_dir` cannot be read back (None: it looks intact).

    With its files.json: every file listed must have its size and CRC-32. Without one (a step
    written before files.json existed, or a run killed just after Orbax finished it): the JSON
    metadata of each of `items` must parse. Reads no array through Orbax.
    """
    step_dir = Path(step_dir)
    manifest = step_dir / FILES_MANIFEST
    if manifest.exists():
        try:
            files = json.loads(manifest.read_text())["files"]
            files = {str(k): (int(v[0]), int(v[1])) for k, v in files.items()}
        except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError) as e:
            return f"{FILES_MANIFEST} cannot be read ({_first_line(e)[:80]})"
        for name, (size, crc) in files.items():
            path = step_dir / name
            if not path.is_file():
                return f"{name} is missing"
            if path.stat().st_size != size:
                return f"{name} has {path.stat().st_size} bytes, {size} were written"
            if _crc32(path) != crc:
                return f"{name} has changed since it was written (CRC-32)"
        return None
    for item in items:
        item_dir = step_dir / item
        if not item_dir.is_dir():
            return f"{item}/ is missing"
        if (item_dir / "_METADATA").exists() or (item_dir / "manifest.ocdbt").exists():
            problem = _json_damage(item_dir / "_METADATA")  # an array tree
        else:
            problem = _json_damage(item_dir / "metadata")  # a JSON item
        if problem:
            return f"{item}/{problem}"
    return None


def _aside_name(step_dir: Path) -> Path:
    """Where `_move_aside` puts a damaged step directory: <step>.corrupt (.corrupt.2, ...)."""
    target, n = step_dir.with_name(step_dir.name + CORRUPT_SUFFIX), 1
    while target.exists():
        n += 1
        target = step_dir.with_name(f"{step_dir.name}{CORRUPT_SUFFIX}.{n}")
    return target


def _move_aside(step_dir: Path) -> Path:
    """Renames a damaged step directory to <step>.corrupt (.corrupt.2, ... if taken).

    With several processes, all call it: process 0 renames once all have read the directory,
    and all return once it has."""
    distributed.barrier(f"jaxkart: checkpoint {step_dir.name} found damaged")
    target = _aside_name(step_dir)
    if distributed.is_main():
        os.rename(step_dir, target)
    distributed.barrier(f"jaxkart: checkpoint {step_dir.name} moved aside")
    return target


def _quiet_failed_read() -> None:
    """After Orbax failed to read a checkpoint: collect the reads it left pending now (at
    interpreter exit they print tracebacks), and keep asyncio's "exception was never retrieved"
    reports of them off stderr."""
    asyncio_logger = logging.getLogger("asyncio")
    if not any(isinstance(f, _NeverRetrievedFilter) for f in asyncio_logger.filters):
        asyncio_logger.addFilter(_NeverRetrievedFilter())
    # A read finishing in a worker thread while its loop closes: asyncio's future chaining
    # checks the loop is open, then calls into it (a race), and concurrent.futures logs the
    # callback's "Event loop is closed" with its traceback (seen once in CI under load).
    futures_logger = logging.getLogger("concurrent.futures")
    if not any(isinstance(f, _ClosedLoopFilter) for f in futures_logger.filters):
        futures_logger.addFilter(_ClosedLoopFilter())
    # Reads still running when their event loop closes raise "Event loop is closed" in Orbax's
    # threads or as unraisable exceptions (at exit, under load): nothing is lost, keep them off
    # stderr. Every other exception is reported as before.
    if not getattr(sys.unraisablehook, "_jaxkart", False):
        sys.unraisablehook = _unless_closed_loop(sys.unraisablehook, lambda a: a.exc_value)
        threading.excepthook = _unless_closed_loop(threading.excepthook, lambda a: a.exc_value)
    # A read's completion callback run from the array store's own thread: its "Event loop is
    # closed" (asyncio's call_soon_threadsafe) goes to sys.excepthook, a bare traceback
    # (seen once beside a training, session 28).
    if not getattr(sys.excepthook, "_jaxkart", False):
        sys.excepthook = _unless_closed_loop(sys.excepthook, lambda kind, value, tb: value)
    gc.collect()


# Orbax's read coroutines: one abandoned after a refused restore can raise its read's error when
# it is finalised ("Exception ignored in: <coroutine object ...>"), seen once in a full suite.
_ABANDONED_READS = ("_read_array_index_and_device_put",)


def _unless_closed_loop(hook, value_of):
    """`hook`, silent for the RuntimeError("Event loop is closed") of an abandoned read, and for
    the error an abandoned read coroutine raises when it is finalised."""
    def quiet(*args):  # one hook-args object, or sys.excepthook's (type, value, traceback)
        if _is_closed_loop(value_of(*args)):
            return
        if getattr(getattr(args[0], "object", None), "__name__", "") in _ABANDONED_READS:
            return
        hook(*args)
    quiet._jaxkart = True
    return quiet


class _NeverRetrievedFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "exception was never retrieved" not in str(record.msg)


def _is_closed_loop(value) -> bool:
    return isinstance(value, RuntimeError) and "Event loop is closed" in str(value)


class _ClosedLoopFilter(logging.Filter):
    """Drops a log record whose exception is an abandoned read's "Event loop is closed"."""
    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.exc_info and _is_closed_loop(record.exc_info[1]))


LATEST_ITEMS = ("state", "data", "progress")  # what restoring a full checkpoint reads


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
        self._finish(self.latest)  # Orbax waits for the previous save here anyway
        self.latest.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(dict(data_state)),
            config=ocp.args.JsonSave(config_to_dict(config)),
            progress=ocp.args.JsonSave({"format_version": FORMAT_VERSION, **progress})))

    def save_best(self, step: int, variables: Mapping, config, val_loss: float) -> None:
        """Saves the model variables as the best so far (the caller checks it improved)."""
        if step in self.best.all_steps():
            return  # a resumed run re-evaluating a step already saved
        self._finish(self.best)
        self.best.save(step, args=ocp.args.Composite(
            variables=ocp.args.StandardSave(dict(variables)),
            config=ocp.args.JsonSave(config_to_dict(config)),
            progress=ocp.args.JsonSave({"format_version": FORMAT_VERSION, VAL_LOSS: val_loss})),
            metrics={VAL_LOSS: float(val_loss)})

    def restore(self, abstract_state: Any, step: int | None = None,
                say=logging.warning) -> tuple[Any, dict, dict]:
        """(state, data iterator state, progress) of `step`, by default of the newest
        checkpoint that can be read: a damaged one is moved aside to `<step>.corrupt` (never
        deleted), `say` gets one line about it, and the next older one is tried."""
        if step is not None:
            return self._restore_step(abstract_state, step)
        moved, problems = [], []
        for candidate in sorted(self.latest.all_steps(), reverse=True):
            try:
                restored = self._restore_step(abstract_state, candidate)
            except DamagedCheckpointError as e:
                moved.append(_move_aside(Path(self.latest.directory) / str(candidate)).name)
                self.latest.reload()
                problems.append(str(e))
                continue
            if moved:
                say(f"{'; '.join(problems)}: moved aside to {', '.join(moved)}; resumed from "
                    f"{self.latest.directory}/{candidate}, the newest intact checkpoint")
            return restored
        if moved:
            raise CheckpointError(
                f"{'; '.join(problems)}: moved aside to {', '.join(moved)}, and no intact "
                f"checkpoint is left in {self.latest.directory}; rerun the same command to start "
                f"the run over from step 0")
        raise CheckpointError(f"no checkpoint in {self.latest.directory}")

    def _restore_step(self, abstract_state: Any, step: int) -> tuple[Any, dict, dict]:
        where = f"checkpoint {self.latest.directory}/{step}"
        step_dir = Path(self.latest.directory) / str(step)
        problem = checkpoint_damage(step_dir, LATEST_ITEMS)
        if problem:
            raise DamagedCheckpointError(f"{where} is damaged ({problem})")
        try:
            restored = self.latest.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state),
                data=ocp.args.JsonRestore(), progress=ocp.args.JsonRestore()))
        except Exception as e:  # noqa: BLE001 - orbax and tensorstore raise many kinds
            _quiet_failed_read()
            if (step_dir / FILES_MANIFEST).exists():  # its files are as written: a mismatch
                raise CheckpointError(f"{where} does not fit this model ({_first_line(e)}): "
                                      f"resume it with the code that wrote it, or use another "
                                      f"workdir") from None
            raise DamagedCheckpointError(f"{where} cannot be read ({_first_line(e)})") from None
        return restored.state, restored.data, restored.progress

    def _finish(self, manager: ocp.CheckpointManager) -> None:
        """Waits for `manager`'s saves, then records the files of its finished steps (process 0,
        which finishes them)."""
        manager.wait_until_finished()
        if not distributed.is_main():
            return
        for step in manager.all_steps():
            step_dir = Path(manager.directory) / str(step)
            if step_dir.is_dir() and not (step_dir / FILES_MANIFEST).exists():
                write_files_manifest(step_dir)

    def wait(self) -> None:
        self._finish(self.latest)
        self._finish(self.best)

    def close(self) -> None:
        self.latest.close()
        self.best.close()


def _first_line(error: BaseException) -> str:
    text = str(error).split(" See full TensorStore details")[0].strip().splitlines()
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
    `config` is upgraded (`upgrade_config`): every field of today's config is there.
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
        problem = checkpoint_damage(directory / str(step), (item, "config", "progress"))
        if problem:
            raise CheckpointError(f"checkpoint {directory}/{step} is damaged ({problem}): "
                                  f"retrain it, or use the run's other checkpoint")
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
            _quiet_failed_read()
            raise CheckpointError(f"checkpoint {directory}/{step} cannot be read as a jaxkart "
                                  f"checkpoint ({_first_line(e)})") from None
    finally:
        manager.close()
    version = (restored.progress or {}).get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {directory}/{step} has format version {version}, "
                              f"this code reads {FORMAT_VERSION}")
    config = upgrade_config(restored.config)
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
    """Shapes of the variables a policy applies for (upgraded) `config` (a frozen encoder
    included): its task's `expected_variables`."""
    from jaxkart import tasks  # here: checkpoints itself needs no model

    if config.task not in tasks.TASKS:
        raise CheckpointError(f"the config's task {config.task!r} is none this code knows "
                              f"({', '.join(tasks.TASKS)})")
    return tasks.get(config.task).expected_variables(config.model)


def nonfinite_leaves(tree: Any) -> tuple[list[str], int]:
    """(paths of the floating-point arrays of `tree` holding NaN or inf, number of arrays)."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    bad = [jax.tree_util.keystr(path) for path, leaf in flat
           if np.issubdtype(np.asarray(leaf).dtype, np.inexact)
           and not np.all(np.isfinite(np.asarray(leaf)))]
    return bad, len(flat)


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
