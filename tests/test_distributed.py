"""Several training processes as one run (jax.distributed, gloo on localhost): the data shards,
the flags, and train.py run as 2 processes of one CPU device each.

The 2-process runs check that after 20 steps both processes hold the same parameters, that they
equal a single-process run with the same global batch (bit for bit with the batch split over 2
devices of that process, as the processes split it; up to float rounding on one device, which
adds the gradient up in another order), and that a pair killed with kill -9 of one process after a
checkpoint, rerun with the same commands, ends bit-identical to the uninterrupted pair (its
newest checkpoint damaged too: process 0 moves it aside, both resume from the one before).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import TINY_IMAGES, tiny_dt_config, write_synthetic_store

from jaxkart import checkpoints, distributed, input_pipeline, training
from jaxkart import metrics as metrics_lib

ROOT = Path(__file__).resolve().parents[1]
STEPS, CHECKPOINT_EVERY, EVAL_EVERY, LOG_EVERY = 20, 4, 10, 2


# --- the data shards (in-process) ------------------------------------------------------------

class NumberedFrames:
    """A source of 4x4 frames whose pixels say which example and which column they are."""

    def __init__(self, count: int):
        self.count = count

    def __len__(self):
        return self.count

    def __getitem__(self, i):
        images = np.zeros((4, 4, 3), np.uint8)
        images[..., 0] = i
        images[..., 1] = np.arange(4)[None, :]  # mirrored by a horizontal flip
        return {"images": images, "mask": np.array(True)}


def _take(dataset, count):
    iterator = iter(dataset)
    return [next(iterator) for _ in range(count)], iterator.get_state()


@pytest.mark.parametrize("shard_count", [2, 4])
def test_shards_of_the_training_stream_stack_to_the_unsharded_batches(shard_count):
    source = NumberedFrames(7)  # 7 examples, batches of 4: batches straddle the epochs
    kwargs = dict(batch_size=4, seed=3, horizontal_flip=True)
    whole, whole_state = _take(input_pipeline.train_dataset(source, **kwargs), 12)
    shards = [_take(input_pipeline.train_dataset(source, **kwargs, shard_index=p,
                                                 shard_count=shard_count), 12)
              for p in range(shard_count)]
    for step, batch in enumerate(whole):
        for key in batch:
            stacked = np.concatenate([batches[step][key] for batches, _ in shards])
            np.testing.assert_array_equal(stacked, batch[key], err_msg=f"step {step} {key}")
    assert all(state == whole_state for _, state in shards)  # one data state for all
    # a finite stream ends at the same step in every shard
    lengths = {len(list(input_pipeline.train_dataset(source, **kwargs, num_epochs=3,
                                                     shard_index=p, shard_count=shard_count)))
               for p in range(shard_count)}
    assert lengths == {len(list(input_pipeline.train_dataset(source, **kwargs, num_epochs=3)))}


def test_shards_of_the_validation_batches_stack_to_the_unsharded_ones():
    source = NumberedFrames(5)  # batches of 4: the second has 1 example, shards 1-3 only padding
    whole = list(input_pipeline.eval_batches(source, batch_size=4))
    shards = [list(input_pipeline.eval_batches(source, batch_size=4, shard_index=p,
                                               shard_count=4)) for p in range(4)]
    assert all(len(batches) == len(whole) == 2 for batches in shards)
    for step, batch in enumerate(whole):
        for key in batch:
            stacked = np.concatenate([batches[step][key] for batches in shards])
            np.testing.assert_array_equal(stacked, batch[key], err_msg=f"batch {step} {key}")


def test_a_batch_that_does_not_split_into_the_shards_is_refused():
    with pytest.raises(input_pipeline.DataError, match="does not split into 3 shards"):
        input_pipeline.train_dataset(NumberedFrames(7), batch_size=4, seed=0, shard_count=3)


def test_joining_is_asked_for_by_a_flag_or_the_environment():
    assert not distributed.requested(environ={})
    assert not distributed.requested(environ={distributed.ENV_VAR: "0"})
    assert distributed.requested(environ={distributed.ENV_VAR: "1"})  # SLURM, TPU: no flags
    assert distributed.requested("localhost:1234", 2, 0, environ={})
    assert distributed.requested(process_id=0, environ={})


def test_train_py_without_a_coordinator_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--workdir", str(tmp_path / "run"),
         "--num_processes=2", "--process_id=1"], cwd=ROOT, env=_env(),
        capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    last = [line for line in proc.stderr.splitlines() if line.strip()][-1]
    assert last.startswith("train.py: error: cannot join the other processes"), proc.stderr
    assert not (tmp_path / "run").exists()


# --- train.py as 2 processes -----------------------------------------------------------------

# train.py, each process also keeping its own copy of the parameters at every checkpoint (the
# checkpoint holds one copy for all).
DRIVER = '''
import os, runpy, sys
import jax, numpy as np
from jaxkart import checkpoints

save = checkpoints.Checkpoints.save


def save_and_dump(self, step, tree, *args, **kwargs):
    leaves = jax.tree_util.tree_flatten_with_path(tree["state"]["params"])[0]
    np.savez(os.path.join(os.environ["DUMPS"], f"process{jax.process_index()}_step{step}.npz"),
             **{jax.tree_util.keystr(path): np.asarray(leaf.addressable_data(0))
                for path, leaf in leaves})
    return save(self, step, tree, *args, **kwargs)


checkpoints.Checkpoints.save = save_and_dump
sys.argv[0] = "train.py"
runpy.run_path("train.py", run_name="__main__")
'''

# tests/conftest.py's tiny_dt_config as flags (the single-process run uses that function)
TRAIN_FLAGS = ["--config", "configs/default.py", "--config.data.window=episode",
               "--config.data.batch_size=2", f"--config.model.image_shape={TINY_IMAGES}",
               "--config.model.encoder_channels=(4, 8)", "--config.model.context_length=16",
               "--config.optim.learning_rate=0.003", "--config.optim.warmup_steps=5",
               "--config.train.progress_bar=False", f"--config.train.steps={STEPS}",
               f"--config.train.checkpoint_every={CHECKPOINT_EVERY}",
               f"--config.train.eval_every={EVAL_EVERY}", f"--config.train.log_every={LOG_EVERY}",
               "--config.train.max_eval_batches=1"]
TRAIN_SETTINGS = dict(steps=STEPS, checkpoint_every=CHECKPOINT_EVERY, eval_every=EVAL_EVERY,
                      log_every=LOG_EVERY, max_eval_batches=1)

JAX_CACHE: Path | None = None


@pytest.fixture(scope="module", autouse=True)
def _jax_cache(module_jax_cache):
    global JAX_CACHE
    JAX_CACHE = module_jax_cache


def _env(**extra) -> dict:
    # As tests/test_reliability.py: unoptimised XLA compiles faster, the reruns load their
    # programs from a persistent cache, the system allocator spares train.py its restart.
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAXKART_MALLOC="system", PYTHONUNBUFFERED="1",
               XLA_FLAGS="--xla_backend_optimization_level=0", **extra)
    for name in list(env):  # a cluster's own settings (a CI job under SLURM) would be read
        if name == distributed.ENV_VAR or name.startswith(("SLURM_", "OMPI_", "PMI_")):
            del env[name]
    if JAX_CACHE is not None:
        env.update(JAX_COMPILATION_CACHE_DIR=str(JAX_CACHE),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


class Pair:
    """The same train.py command started as processes 0 and 1 of one run."""

    def __init__(self, base: Path, name: str, store: Path, port: int, attempt: int = 0):
        self.workdir, self.dumps = base / name, base / f"{name}_dumps"
        self.dumps.mkdir(exist_ok=True)
        driver = base / "driver.py"
        driver.write_text(DRIVER)
        self.logs = [base / f"{name}_process{p}_{attempt}.log" for p in range(2)]
        self.procs = []
        for p in range(2):
            command = [sys.executable, str(driver), *TRAIN_FLAGS,
                       f"--config.data.store={store}", "--workdir", str(self.workdir),
                       f"--coordinator_address=localhost:{port}", "--num_processes=2",
                       f"--process_id={p}"]
            with open(self.logs[p], "w") as log:
                self.procs.append(subprocess.Popen(
                    command, cwd=ROOT, env=_env(DUMPS=str(self.dumps)), stdout=log,
                    stderr=subprocess.STDOUT))

    def output(self, p: int) -> str:
        return self.logs[p].read_text()[-3000:]

    def finish(self, timeout: float = 300) -> None:
        for p, proc in enumerate(self.procs):
            assert proc.wait(timeout=timeout) == 0, self.output(p)

    def kill(self, p: int) -> None:
        os.kill(self.procs[p].pid, signal.SIGKILL)
        self.procs[p].wait()

    def stop_survivor(self, p: int, timeout: float = 30) -> str:
        """Waits for process `p` to stop after the other's death; kill -9 if it does not."""
        try:
            self.procs[p].wait(timeout=timeout)
            return f"stopped by itself (exit {self.procs[p].returncode})"
        except subprocess.TimeoutExpired:
            self.kill(p)
            return "still running: killed"


def _steps(directory: Path) -> list[int]:
    return sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit()) \
        if directory.is_dir() else []


def _dump(pair: Pair, process: int, step: int) -> dict:
    with np.load(pair.dumps / f"process{process}_step{step}.npz") as data:
        return dict(data)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """4 episodes of 10-16 steps, 24x32 frames (3 train, 1 validation)."""
    return write_synthetic_store(tmp_path_factory.mktemp("distributed") / "store",
                                 num_episodes=4, min_steps=10, max_steps=16,
                                 image_shape=TINY_IMAGES, seed=2)


@pytest.fixture(scope="module")
def straight(store, tmp_path_factory):
    """An uninterrupted 2-process run of STEPS steps, and beside it the same run as one process
    of 2 devices (the same global batch split the same way)."""
    base = tmp_path_factory.mktemp("straight")
    pair = Pair(base, "run", store, _free_port())
    env = _env()
    env["XLA_FLAGS"] += " --xla_force_host_platform_device_count=2"
    with open(base / "two_devices.log", "w") as log:
        one = subprocess.Popen([sys.executable, "train.py", *TRAIN_FLAGS,
                                f"--config.data.store={store}", "--workdir",
                                str(base / "two_devices")], cwd=ROOT, env=env, stdout=log,
                               stderr=subprocess.STDOUT)
        pair.finish()
        assert one.wait(timeout=300) == 0, (base / "two_devices.log").read_text()[-3000:]
    pair.two_devices = base / "two_devices"
    return pair


@pytest.mark.slow
def test_two_processes_hold_the_same_parameters_and_write_each_file_once(straight):
    for step in range(CHECKPOINT_EVERY, STEPS + 1, CHECKPOINT_EVERY):
        first, second = _dump(straight, 0, step), _dump(straight, 1, step)
        assert first.keys() == second.keys()
        for key in first:
            np.testing.assert_array_equal(first[key], second[key], err_msg=f"step {step} {key}")
    workdir = straight.workdir
    # one checkpoint for both (the last keep_checkpoints), each with process 0's files.json
    assert _steps(workdir / "checkpoints") == [12, 16, 20]
    assert all((workdir / "checkpoints" / str(s) / checkpoints.FILES_MANIFEST).is_file()
               for s in (12, 16, 20))
    assert _steps(workdir / "best") and (workdir / metrics_lib.PLOT_FILE).is_file()
    # metrics.jsonl written by process 0 alone: each record once
    records = metrics_lib.read_metrics(workdir / metrics_lib.METRICS_FILE)
    train_steps = [r["step"] for r in records if "train/loss" in r]
    assert train_steps == list(range(LOG_EVERY, STEPS + 1, LOG_EVERY))
    assert [r["step"] for r in records if "val/loss" in r] == [EVAL_EVERY, STEPS]
    assert all(r["perf/timesteps_per_s"] > 0 for r in records if "train/loss" in r)


@pytest.mark.slow
def test_two_processes_train_as_one_process_with_the_same_global_batch(straight, store,
                                                                         tmp_path):
    # One process driving 2 devices runs the same program on the same split: bit-identical.
    for which in ("latest", "best"):
        jax.tree.map(np.testing.assert_array_equal,
                     checkpoints.load_for_inference(straight.workdir, which)[1],
                     checkpoints.load_for_inference(straight.two_devices, which)[1])
    # One process on one device adds the batch up in another order: equal up to rounding.
    config = tiny_dt_config(store, **TRAIN_SETTINGS)
    single = tmp_path / "single"
    training.train_and_evaluate(config, single)
    # the same config (config.json), so the same global batches
    assert (json.loads((single / checkpoints.CONFIG_FILE).read_text())
            == json.loads((straight.workdir / checkpoints.CONFIG_FILE).read_text()))
    for which in ("latest", "best"):
        two = _flat(checkpoints.load_for_inference(straight.workdir, which)[1])
        one = _flat(checkpoints.load_for_inference(single, which)[1])
        assert two.keys() == one.keys()
        for key in two:
            np.testing.assert_allclose(two[key], one[key], rtol=1e-5, atol=1e-5, err_msg=key)
    losses = [[(r["step"], r.get("train/loss", r.get("val/loss")))
               for r in metrics_lib.read_metrics(workdir / metrics_lib.METRICS_FILE)]
              for workdir in (straight.workdir, single)]
    assert [s for s, _ in losses[0]] == [s for s, _ in losses[1]]
    np.testing.assert_allclose([v for _, v in losses[0]], [v for _, v in losses[1]], rtol=1e-5)


def _flat(variables) -> dict[str, np.ndarray]:
    """{path: array}, without the key biases: they get no gradient (softmax ignores them), so
    Adam scales their rounding noise up to steps of any size."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(variables)[0]:
        key, leaf = jax.tree_util.keystr(path), np.asarray(leaf)
        flat[key] = leaf[[0, 2]] if key.endswith("['qkv']['bias']") else leaf  # q, k, v
    return flat


@pytest.mark.slow
def test_a_pair_killed_after_a_checkpoint_resumes_bit_identical(straight, store, tmp_path):
    port = _free_port()
    pair = Pair(tmp_path, "run", store, port)
    deadline = time.monotonic() + 300
    while 2 * CHECKPOINT_EVERY not in _steps(pair.workdir / "checkpoints"):
        assert time.monotonic() < deadline, pair.output(0)
        assert all(proc.poll() is None for proc in pair.procs), pair.output(0) + pair.output(1)
        time.sleep(0.02)
    pair.kill(0)  # the coordinator, the writer of files.json and metrics.jsonl
    survivor = pair.stop_survivor(1)
    killed_at = _steps(pair.workdir / "checkpoints")
    assert max(killed_at) < STEPS, f"killed part-way, not at {killed_at} ({survivor})"
    # and its newest checkpoint damaged: the rerun moves it aside (process 0, once) and resumes
    # from the one before
    newest, resumed = killed_at[-1], killed_at[-2]
    (pair.workdir / "checkpoints" / str(newest) / "state" / "_METADATA").write_text("{garbage")
    rerun = Pair(tmp_path, "run", store, port, attempt=1)  # the same commands
    rerun.finish()
    assert f"resumed from {rerun.workdir.absolute()}/checkpoints/{resumed}" in rerun.output(0)
    assert f"moved aside to {newest}.corrupt" in rerun.output(1)  # each says it, one renames
    assert [p.name for p in (rerun.workdir / "checkpoints").iterdir()
            if checkpoints.CORRUPT_SUFFIX in p.name] == [f"{newest}.corrupt"]
    for which in ("latest", "best"):
        jax.tree.map(np.testing.assert_array_equal,
                     checkpoints.load_for_inference(rerun.workdir, which)[1],
                     checkpoints.load_for_inference(straight.workdir, which)[1])
    for process in range(2):
        final, reference = _dump(rerun, process, STEPS), _dump(straight, process, STEPS)
        for key in reference:
            np.testing.assert_array_equal(final[key], reference[key], err_msg=key)
    strip = lambda records: [{k: v for k, v in r.items() if not k.startswith("perf/")}  # noqa: E731
                             for r in records]
    assert (strip(metrics_lib.read_metrics(rerun.workdir / metrics_lib.METRICS_FILE))
            == strip(metrics_lib.read_metrics(straight.workdir / metrics_lib.METRICS_FILE)))
