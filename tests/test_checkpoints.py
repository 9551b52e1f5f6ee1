"""jaxkart.checkpoints on its own: the Checkpoints manager, damage checks, loading for inference.

tests/test_reliability.py drives damaged checkpoints through training.train_and_evaluate and
evaluation; tests/test_training.py round-trips a trained run. Here the module's own API is
checked directly on a tiny train state, without training: exact round trips of every state
field, pruning, best-vs-latest selection, each damage report, the `.corrupt[.N]` naming, a
shape mismatch told apart from damage, workdir checks, and the shipped model (read only).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from configs import default
from jaxkart import checkpoints, models, training

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_MODEL = ROOT / "results" / "lighthouse" / "model"


@pytest.fixture(scope="module")
def config():
    """The default (tiny) DT config."""
    return default.get_config()


@pytest.fixture(scope="module")
def initial_state(config):
    """The step-0 TrainState of `config` (on the device: restore targets take its shardings)."""
    task = training.make_task(config)
    state, encoder = training.create_train_state(config, task, load_init=False)
    assert encoder is None
    return state


def state_at(state: training.TrainState, step: int) -> training.TrainState:
    """`state` (host arrays) with every float leaf (params, BatchNorm stats, Adam moments)
    replaced by random values seeded by `step`, so that two steps' states differ in every
    array."""
    rng = np.random.default_rng(step)

    def randomize(x):
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating):  # positive: BatchNorm variances stay valid
            return rng.uniform(0.5, 1.5, x.shape).astype(x.dtype)
        return x

    return training.TrainState(
        step=np.array(step, np.int32), params=jax.tree.map(randomize, state.params),
        batch_stats=jax.tree.map(randomize, state.batch_stats),
        opt_state=jax.tree.map(randomize, state.opt_state),
        rng=np.asarray(jax.random.PRNGKey(step), state.rng.dtype))


def checkpoint_tree(state: training.TrainState) -> dict:
    """What training stores in a full checkpoint (no frozen encoder)."""
    return {"state": state._asdict(), "encoder": None}


def variables_of(state: training.TrainState) -> dict:
    return {"params": state.params, "batch_stats": state.batch_stats}


def assert_trees_equal(a, b) -> None:
    """Same structure, dtypes and bits in every leaf."""
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def save_run(workdir: Path, config, initial_state, steps=(1, 2, 3), best=None, keep=3) -> dict:
    """Saves full checkpoints at `steps` (and `best`: {step: val_loss}); returns the states."""
    states = {}
    saver = checkpoints.Checkpoints(workdir, max_to_keep=keep)
    for step in steps:
        states[step] = state_at(initial_state, step)
        saver.save(step, checkpoint_tree(states[step]), {"position": step, "epoch": 0}, config,
                   {"best_val_loss": 1.0 / step})
        if best and step in best:
            saver.save_best(step, variables_of(states[step]), config, best[step])
    saver.wait()
    saver.close()
    return states


def tree_files(directory: Path) -> dict:
    """{relative path: (size, mtime_ns)} of every file and directory under `directory`."""
    return {str(p.relative_to(directory)): (p.stat().st_size if p.is_file() else -1,
                                            p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*"))}


def largest_file(directory: Path) -> Path:
    return max((p for p in directory.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


# --- save and restore ----------------------------------------------------------------------------

def test_full_checkpoint_round_trip_is_bit_identical(tmp_path, config, initial_state):
    """Every TrainState field, the data iterator state and the progress come back exactly, in a
    fresh manager (as a resumed process would open it)."""
    states = save_run(tmp_path / "run", config, initial_state, steps=(7,))
    reader = checkpoints.Checkpoints(tmp_path / "run")
    assert reader.latest_step() == 7
    restored, data_state, progress = reader.restore(
        checkpoints.abstract_like(checkpoint_tree(initial_state)))
    reader.close()
    assert int(restored["state"]["step"]) == 7
    assert_trees_equal(restored["state"], states[7]._asdict())
    assert restored["encoder"] is None
    assert data_state == {"position": 7, "epoch": 0}
    assert progress == {"format_version": checkpoints.FORMAT_VERSION, "best_val_loss": 1 / 7}
    # the saved config is the run's, tuples included
    saved = json.loads((tmp_path / "run" / "checkpoints" / "7" / "config" / "metadata")
                       .read_text())
    assert checkpoints.config_from_dict(saved).to_dict() == config.to_dict()


def test_restore_takes_the_newest_or_the_step_asked_and_old_ones_are_pruned(
        tmp_path, config, initial_state):
    states = save_run(tmp_path / "run", config, initial_state, steps=(1, 2, 3, 4), keep=2)
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["3", "4"]
    reader = checkpoints.Checkpoints(tmp_path / "run", max_to_keep=2)
    target = checkpoints.abstract_like(checkpoint_tree(initial_state))
    newest, data_state, _ = reader.restore(target)
    assert_trees_equal(newest["state"], states[4]._asdict()) and data_state["position"] == 4
    older, data_state, _ = reader.restore(target, step=3)
    assert_trees_equal(older["state"], states[3]._asdict()) and data_state["position"] == 3
    reader.close()


def test_saving_a_step_already_saved_keeps_the_first(tmp_path, config, initial_state):
    """A resumed run redoing a saved step does not overwrite it (full or best)."""
    first, second = state_at(initial_state, 5), state_at(initial_state, 6)
    saver = checkpoints.Checkpoints(tmp_path / "run")
    saver.save(5, checkpoint_tree(first), {"position": 1}, config, {})
    saver.save_best(5, variables_of(first), config, 0.5)
    saver.wait()
    saver.save(5, checkpoint_tree(second), {"position": 2}, config, {})
    saver.save_best(5, variables_of(second), config, 0.1)
    saver.wait()
    restored, data_state, _ = saver.restore(
        checkpoints.abstract_like(checkpoint_tree(initial_state)))
    saver.close()
    assert_trees_equal(restored["state"]["params"], first.params)
    assert data_state == {"position": 1}
    _, variables = checkpoints.load_for_inference(tmp_path / "run", "best")
    assert_trees_equal(jax.device_get(variables["params"]), first.params)


# --- best and latest -------------------------------------------------------------------------------

def test_best_is_the_lowest_val_loss_and_latest_the_newest_step(tmp_path, config, initial_state):
    workdir = tmp_path / "run"
    saver = checkpoints.Checkpoints(workdir)
    assert saver.best_val_loss() == float("inf")  # nothing saved yet
    saver.close()
    # step 3's loss is worse than step 2's: the best stays at 2 (only one best is kept)
    states = save_run(workdir, config, initial_state, steps=(1, 2, 3), best={2: 0.5, 3: 0.9})
    assert [p.name for p in (workdir / "best").iterdir()] == ["2"]
    reopened = checkpoints.Checkpoints(workdir)
    assert reopened.best_val_loss() == 0.5
    reopened.close()

    loaded_config, best = checkpoints.load_for_inference(workdir, "best")
    _, latest = checkpoints.load_for_inference(workdir, "latest")
    assert_trees_equal(jax.device_get(best), variables_of(states[2]))
    assert_trees_equal(jax.device_get(latest), variables_of(states[3]))
    assert loaded_config.to_dict() == config.to_dict()
    assert isinstance(loaded_config.model.image_shape, tuple)
    device = jax.local_devices()[0]
    assert all(leaf.devices() == {device} for leaf in jax.tree.leaves(best))

    # a lower loss later replaces it
    saver = checkpoints.Checkpoints(workdir)
    better = state_at(initial_state, 4)
    saver.save_best(4, variables_of(better), config, 0.2)
    saver.wait()
    assert saver.best_val_loss() == 0.2
    saver.close()
    assert [p.name for p in (workdir / "best").iterdir()] == ["4"]
    _, best = checkpoints.load_for_inference(workdir, "best")
    assert_trees_equal(jax.device_get(best), variables_of(better))


def test_load_for_inference_refuses_what_it_cannot_use(tmp_path, config, initial_state):
    workdir = tmp_path / "run"
    save_run(workdir, config, initial_state, steps=(1,), best={1: 0.3})
    with pytest.raises(checkpoints.CheckpointError, match="which must be 'best' or 'latest'"):
        checkpoints.load_for_inference(workdir, "newest")
    only_latest = tmp_path / "only_latest"
    save_run(only_latest, config, initial_state, steps=(1,))
    shutil.rmtree(only_latest / "best")
    with pytest.raises(checkpoints.CheckpointError, match="no best checkpoint"):
        checkpoints.load_for_inference(only_latest, "best")
    checkpoints.load_for_inference(only_latest, "latest")  # the other one still loads

    # another format version (rewritten consistently, files.json included): refused by name
    step_dir = workdir / "best" / "1"
    metadata = step_dir / "progress" / "metadata"
    progress = json.loads(metadata.read_text())
    metadata.write_text(json.dumps(dict(progress, format_version=99)))
    checkpoints.write_files_manifest(step_dir)
    with pytest.raises(checkpoints.CheckpointError, match="format version 99"):
        checkpoints.load_for_inference(workdir, "best")

    # a config whose model the variables do not fit
    other = default.get_config()
    other.model.embed_dim = 48
    wrong = tmp_path / "wrong"
    saver = checkpoints.Checkpoints(wrong)
    saver.save_best(1, variables_of(initial_state), other, 0.3)
    saver.wait()
    saver.close()
    with pytest.raises(checkpoints.CheckpointError, match="does not fit the model"):
        checkpoints.load_for_inference(wrong)


# --- non-finite parameters -------------------------------------------------------------------------

def test_nonfinite_leaves_names_every_nan_or_inf_float_array():
    tree = {"a": {"kernel": np.ones((2, 2), np.float32), "bias": np.array([0.0, np.nan])},
            "b": np.array([np.inf], np.float16), "c": np.array([-np.inf, 1.0]),
            "step": np.int32(3), "count": np.array([1, 2], np.int64)}
    bad, total = checkpoints.nonfinite_leaves(tree)
    assert sorted(bad) == ["['a']['bias']", "['b']", "['c']"] and total == 6
    assert checkpoints.nonfinite_leaves({"x": np.zeros(3), "n": np.int8(1)}) == ([], 2)


def test_a_saved_nan_parameter_is_found_after_loading(tmp_path, config, initial_state):
    """Loading does not hide a NaN: the checker callers refuse with (evaluate, training) names
    exactly the poisoned array of the loaded variables."""
    state = state_at(initial_state, 1)
    flat, treedef = jax.tree_util.tree_flatten_with_path(state.params)
    path, leaf = flat[len(flat) // 2]
    poisoned = np.array(leaf)
    poisoned.flat[0] = np.nan
    params = jax.tree.unflatten(treedef, [poisoned if p == path else x for p, x in flat])
    saver = checkpoints.Checkpoints(tmp_path / "run")
    saver.save_best(1, {"params": params, "batch_stats": state.batch_stats}, config, 0.3)
    saver.wait()
    saver.close()
    _, variables = checkpoints.load_for_inference(tmp_path / "run")
    bad, total = checkpoints.nonfinite_leaves(variables)
    assert bad == ["['params']" + jax.tree_util.keystr(path)]
    assert total == len(jax.tree.leaves(variables))


# --- damage --------------------------------------------------------------------------------------

def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


DAMAGE = {  # name -> (damage a step directory, what checkpoint_damage must say)
    "flipped byte": (lambda d: _flip_byte(largest_file(d / "state")), "(CRC-32)"),
    "truncated": (lambda d: os.truncate(largest_file(d / "state"), 5), "were written"),
    "file deleted": (lambda d: largest_file(d / "state").unlink(), "is missing"),
    "garbage files.json": (lambda d: (d / checkpoints.FILES_MANIFEST).write_text("{"),
                           "files.json cannot be read"),
}


def test_checkpoint_damage_names_each_kind_of_damage(tmp_path, config, initial_state):
    save_run(tmp_path / "run", config, initial_state, steps=(1,))
    intact = tmp_path / "run" / "checkpoints" / "1"
    assert (intact / checkpoints.FILES_MANIFEST).exists()
    assert checkpoints.checkpoint_damage(intact, checkpoints.LATEST_ITEMS) is None
    for name, (damage, said) in DAMAGE.items():
        copy = Path(shutil.copytree(intact, tmp_path / name.replace(" ", "_")))
        victim = largest_file(copy / "state").relative_to(copy)
        damage(copy)
        problem = checkpoints.checkpoint_damage(copy, checkpoints.LATEST_ITEMS)
        assert problem and said in problem and "\n" not in problem, (name, problem)
        if name != "garbage files.json":
            assert str(victim) in problem, (name, problem)

    # Without files.json (a step from before it existed): the items' JSON metadata is checked.
    old = Path(shutil.copytree(intact, tmp_path / "old"))
    (old / checkpoints.FILES_MANIFEST).unlink()
    assert checkpoints.checkpoint_damage(old, checkpoints.LATEST_ITEMS) is None
    os.truncate(old / "state" / "_METADATA", 10)
    assert "state/_METADATA cannot be read" in checkpoints.checkpoint_damage(
        old, checkpoints.LATEST_ITEMS)
    shutil.rmtree(old / "data")
    assert checkpoints.checkpoint_damage(old, ("data",)) == "data/ is missing"


def test_a_damaged_newest_is_moved_aside_numbered_and_the_previous_restored(
        tmp_path, config, initial_state):
    workdir = tmp_path / "run"
    states = save_run(workdir, config, initial_state, steps=(1, 2))
    target = checkpoints.abstract_like(checkpoint_tree(initial_state))
    latest = workdir / "checkpoints"
    os.truncate(largest_file(latest / "2" / "state"), 5)
    damaged = tree_files(latest / "2")

    reader = checkpoints.Checkpoints(workdir)
    with pytest.raises(checkpoints.DamagedCheckpointError, match="is damaged"):
        reader.restore(target, step=2)  # a step asked for by number is not moved
    assert (latest / "2").is_dir()
    said = []
    restored, data_state, _ = reader.restore(target, say=said.append)
    assert_trees_equal(restored["state"], states[1]._asdict()) and data_state["position"] == 1
    assert len(said) == 1 and "\n" not in said[0]
    assert "checkpoints/2" in said[0] and "2.corrupt" in said[0] and "checkpoints/1" in said[0]
    assert tree_files(latest / "2.corrupt") == damaged  # as it was, not deleted
    assert reader.latest_step() == 1

    # the rerun saves step 2 again; damaged too, it goes to 2.corrupt.2 (the first one kept)
    again = state_at(initial_state, 22)
    reader.save(2, checkpoint_tree(again), {"position": 22}, config, {})
    reader.wait()
    _flip_byte(largest_file(latest / "2" / "state"))
    restored, _, _ = reader.restore(target, say=said.append)
    reader.close()
    assert_trees_equal(restored["state"], states[1]._asdict())
    assert sorted(p.name for p in latest.iterdir()) == ["1", "2.corrupt", "2.corrupt.2"]
    assert tree_files(latest / "2.corrupt") == damaged
    assert "2.corrupt.2" in said[1]
    assert checkpoints.has_checkpoint(workdir) and checkpoints.has_any_checkpoint(workdir)


RESTORE_ANOTHER_MODEL = """
import functools, json, sys
import jax
from configs import default
from jaxkart import checkpoints, training
config = default.get_config()
task = training.make_task(config)
state, _ = jax.eval_shape(functools.partial(training.create_train_state, config, task,
                                            load_init=False))
sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
target = checkpoints.abstract_like({"state": state._asdict(), "encoder": None}, sharding)
leaves, treedef = jax.tree.flatten(target)
i = next(i for i, leaf in enumerate(leaves) if len(leaf.shape) == 1)  # one vector one longer
leaves[i] = jax.ShapeDtypeStruct((leaves[i].shape[0] + 1,), leaves[i].dtype, sharding=sharding)
reader = checkpoints.Checkpoints(sys.argv[1])
try:
    reader.restore(jax.tree.unflatten(treedef, leaves))
    error = None
except checkpoints.CheckpointError as e:
    error = {"damaged": isinstance(e, checkpoints.DamagedCheckpointError), "message": str(e)}
reader.close()
print("RESULT " + json.dumps(error))
"""


CLOSED_LOOP_CALLBACKS = """
import concurrent.futures, sys
from jaxkart import checkpoints
checkpoints._quiet_failed_read()
def closed(_):
    raise RuntimeError("Event loop is closed")
def other(_):
    raise ValueError("a real error")
for callback in (closed, other):
    future = concurrent.futures.Future()
    future.add_done_callback(callback)
    future.set_result(None)
# a C-level callback's error goes to sys.excepthook (PyErr_Print): the same two
for error in (RuntimeError("Event loop is closed"), KeyError("a real key")):
    sys.excepthook(type(error), error, None)
"""


def test_an_abandoned_reads_closed_loop_in_a_future_callback_stays_off_stderr():
    """The race CI met once: a read ends in Orbax's thread as its loop closes, asyncio's
    future chaining calls into the closed loop, and concurrent.futures logs the traceback.
    That one is dropped; a callback's other errors are still reported."""
    proc = subprocess.run([sys.executable, "-c", CLOSED_LOOP_CALLBACKS], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Event loop is closed" not in proc.stderr, proc.stderr
    assert "ValueError: a real error" in proc.stderr, proc.stderr
    assert "KeyError: 'a real key'" in proc.stderr, proc.stderr


def test_a_checkpoint_of_another_model_is_refused_in_one_line_not_moved_aside(
        tmp_path, config, initial_state):
    """Intact files that do not fit the restore target are a mismatch, not damage; the
    process says so in one line, without Orbax's tracebacks of its abandoned reads."""
    save_run(tmp_path / "run", config, initial_state, steps=(1,))
    before = tree_files(tmp_path / "run")
    # In a fresh process, as train.py meets it (and its failed reads stay out of this one).
    proc = subprocess.run([sys.executable, "-c", RESTORE_ANOTHER_MODEL, str(tmp_path / "run")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-3000:]
    error = json.loads(lines[-1][len("RESULT "):])
    assert error is not None and not error["damaged"]
    assert "checkpoints/1 does not fit this model" in error["message"]
    assert "\n" not in error["message"]
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr, (
        proc.stderr[-3000:])
    assert tree_files(tmp_path / "run") == before


def test_has_any_checkpoint_counts_moved_aside_steps_only(tmp_path):
    workdir = tmp_path / "run"
    (workdir / "checkpoints").mkdir(parents=True)
    (workdir / "checkpoints" / "4.orbax-checkpoint-tmp-123").mkdir()
    (workdir / "checkpoints" / "notes").mkdir()
    assert not checkpoints.has_checkpoint(workdir)
    assert not checkpoints.has_any_checkpoint(workdir)  # an unfinished save is not trained
    (workdir / "checkpoints" / "4.corrupt.2").mkdir()
    assert not checkpoints.has_checkpoint(workdir)  # nothing to resume from ...
    assert checkpoints.has_any_checkpoint(workdir)  # ... but something trained is kept
    shutil.rmtree(workdir / "checkpoints" / "4.corrupt.2")
    (workdir / "best" / "3").mkdir(parents=True)
    assert checkpoints.has_any_checkpoint(workdir) and not checkpoints.has_checkpoint(workdir)


# --- workdir and config ----------------------------------------------------------------------------

def test_config_json_round_trip_restores_tuples(config):
    data = checkpoints.config_to_dict(config)
    assert json.loads(json.dumps(data)) == data  # plain JSON types
    assert data["model"]["image_shape"] == list(config.model.image_shape)
    back = checkpoints.config_from_dict(data)
    assert back.to_dict() == config.to_dict()
    assert isinstance(back.model.encoder_channels, tuple)


def test_check_workdir_resumes_only_a_matching_config(tmp_path, config, initial_state, caplog):
    workdir = tmp_path / "run"
    assert checkpoints.check_workdir(workdir, config) is False and not workdir.exists()
    checkpoints.init_workdir(workdir, config)
    assert checkpoints.check_workdir(workdir, config) is True

    longer = checkpoints.config_from_dict(checkpoints.config_to_dict(config))
    longer.train.steps = config.train.steps * 2  # a RESUMABLE_CHANGES field
    assert checkpoints.check_workdir(workdir, longer) is True
    checkpoints.init_workdir(workdir, longer)
    assert json.loads((workdir / "config.json").read_text())["train"]["steps"] == longer.train.steps

    changed = checkpoints.config_from_dict(checkpoints.config_to_dict(longer))
    changed.optim.learning_rate = 0.5
    with caplog.at_level("WARNING"):  # nothing trained yet: starts over with the new config
        assert checkpoints.check_workdir(workdir, changed) is False
    assert any("optim.learning_rate" in r.getMessage() for r in caplog.records)
    save_run(workdir, config, initial_state, steps=(1,))
    with pytest.raises(checkpoints.CheckpointError, match="optim.learning_rate: 0.001 -> 0.5"):
        checkpoints.check_workdir(workdir, changed)

    (workdir / "config.json").write_text("{not json")
    with pytest.raises(checkpoints.CheckpointError, match="config.json is not valid JSON"):
        checkpoints.check_workdir(workdir, config)
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(checkpoints.CheckpointError, match="is not a directory"):
        checkpoints.check_workdir(afile, config)


# --- the shipped model (read only) -----------------------------------------------------------------

def test_shipped_model_loads_intact_without_writing_and_drives_the_model():
    before = tree_files(SHIPPED_MODEL)
    info = json.loads((SHIPPED_MODEL / "model.json").read_text())
    step_dir = SHIPPED_MODEL / "best" / str(info["step"])
    assert checkpoints.checkpoint_damage(step_dir, ("variables", "config", "progress")) is None
    config, variables = checkpoints.load_for_inference(SHIPPED_MODEL, "best")
    assert config.task == info["task"] == "dt"
    model = models.DecisionTransformer(config.model)
    out = model.apply(variables, models.dummy_batch(config.model, 1, 4), train=False)
    assert out["steer"].shape == (1, 4)
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree.leaves(out))
    assert tree_files(SHIPPED_MODEL) == before  # nothing written, not even a timestamp


def test_abandoned_read_reports_are_kept_off_stderr_and_others_are_not():
    import types

    from jaxkart.checkpoints import _unless_closed_loop

    async def _read_array_index_and_device_put():  # the name of Orbax's read coroutine
        pass

    async def something_else():
        pass

    seen = []
    quiet = _unless_closed_loop(seen.append, lambda a: a.exc_value)
    for make, error in ((_read_array_index_and_device_put, Exception("reading array index")),
                        (something_else, RuntimeError("Event loop is closed")),
                        (something_else, Exception("a real one"))):
        coroutine = make()
        quiet(types.SimpleNamespace(exc_value=error, object=coroutine))
        coroutine.close()
    assert [str(a.exc_value) for a in seen] == ["a real one"]
