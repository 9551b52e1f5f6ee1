"""Fault injection, in copies: bad episodes, a NaN episode, damaged checkpoints, bad flags and
configs, and kill -9 at several points of a collection, a training and an evaluation.

Every fault of the table of issue 15 ends in one line that names the file or field and says what
to do, a non-zero exit, and nothing written before the input was checked. A damaged checkpoint
is skipped for the newest intact one (moved aside, never deleted); a killed job, rerun, ends with
the same data as an uninterrupted run. Each test records its faults and their outcomes (set
JAXKART_RELIABILITY_LEDGER=path.json to keep them); docs/reliability.md gives the figures.
"""

from __future__ import annotations

import atexit
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import TINY_IMAGES, tiny_dt_config, write_synthetic_store

from configs import default
from jaxkart import checkpoints, episode_store, fileio, input_pipeline, models, training
from jaxkart import metrics as metrics_lib
from jaxkart.evaluation import checks, episodes
from jaxkart.evaluation import protocol as proto

ROOT = Path(__file__).resolve().parents[1]
IMAGES = TINY_IMAGES
RNG = np.random.default_rng(15)  # the random kill delays (seeded: a failure can be rerun)

# --- the ledger: every fault injected here and what became of it --------------------------------

LEDGER: list[dict] = []


def record(fault: str, outcome: str, lost: int = 0) -> None:
    LEDGER.append({"fault": fault, "outcome": outcome, "lost": lost})


def _write_ledger() -> None:
    path = os.environ.get("JAXKART_RELIABILITY_LEDGER")
    if path and LEDGER:
        Path(path).write_text(json.dumps(LEDGER, indent=1) + "\n")


atexit.register(_write_ledger)


# --- helpers -------------------------------------------------------------------------------------

JAX_CACHE: Path | None = None  # the subprocesses' persistent compilation cache (per module)


@pytest.fixture(scope="module", autouse=True)
def _jax_cache(module_jax_cache):
    global JAX_CACHE
    JAX_CACHE = module_jax_cache


def _env() -> dict:
    # Subprocesses check behaviour, not speed: XLA CPU compiles ~1/3 faster unoptimised, and
    # the reruns of one job load its compiled steps from a persistent cache; the system
    # allocator spares train.py its restart.
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAXKART_MALLOC="system", PYTHONUNBUFFERED="1",
               XLA_FLAGS="--xla_backend_optimization_level=0")
    if JAX_CACHE is not None:
        env.update(JAX_COMPILATION_CACHE_DIR=str(JAX_CACHE),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def run(script: str, *args, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / script), *map(str, args)], cwd=ROOT,
                          env=_env(), capture_output=True, text=True, timeout=timeout)


def assert_one_line(proc, prefix: str, *needles: str) -> str:
    """A non-zero exit whose stderr ends in one error line (log lines before it allowed)."""
    assert proc.returncode != 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert lines, proc.stdout[-2000:]
    *logs, last = lines
    assert last.startswith(prefix), proc.stderr[-3000:]
    # the lines before it are absl log lines (I... / W...), never a second message
    assert all(re.match(r"[IW]\d{4} ", line) for line in logs), proc.stderr[-3000:]
    for needle in needles:
        assert needle in last, last
    return last


def assert_one_line_error(error: BaseException, *needles: str) -> str:
    """An error train.py / evaluate.py report as one line (a USER_ERRORS or EvaluationError)."""
    message = str(error)
    assert "\n" not in message and message, message
    for needle in needles:
        assert needle in message, message
    return message


def tree_files(directory: Path) -> dict:
    """{relative path: (size, mtime_ns)} of every file under `directory`."""
    return {str(p.relative_to(directory)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*")) if p.is_file()}


tiny_config = tiny_dt_config


TRAIN_ARGS = ["--config", "configs/default.py", "--config.data.window=episode",
              "--config.data.batch_size=2", f"--config.model.image_shape={IMAGES}",
              "--config.model.encoder_channels=(4, 8)", "--config.model.context_length=16",
              "--config.optim.learning_rate=0.003", "--config.optim.warmup_steps=5",
              "--config.train.progress_bar=False"]


@pytest.fixture(scope="module")
def clean_store(tmp_path_factory):
    """4 episodes of 10-16 steps, 24x32 frames (3 train, 1 validation)."""
    return write_synthetic_store(tmp_path_factory.mktemp("reliability") / "store",
                                 num_episodes=4, min_steps=10, max_steps=16,
                                 image_shape=IMAGES, seed=2)


@pytest.fixture
def store(clean_store, tmp_path):
    """A copy of the clean store to damage."""
    return Path(shutil.copytree(clean_store, tmp_path / "store"))


# --- bad episodes before training (B1, B2, B3) ------------------------------------------------------

VICTIM = "episode_00001"


def _object_npy(path: Path, shape) -> None:
    """An object-dtype .npy (what np.save writes for Python objects), without pickling any."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "|O", "fortran_order": False, "shape": tuple(shape)})
        f.write(b"\x80\x04junk")


def _rewrite(path: Path, change) -> None:
    array = np.load(path, allow_pickle=False)
    np.save(path, change(array), allow_pickle=False)


def _nan_at(index):
    def change(array):
        array = array.copy()
        array[index] = np.nan
        return array
    return change


# name -> (damage the victim episode, the file its one line must name)
EPISODE_FAULTS = {
    "garbage meta.json (B1)": (lambda d: (d / "meta.json").write_text("{garbage"), "meta.json"),
    "meta.json not a dict": (lambda d: (d / "meta.json").write_text("[1, 2]"), "meta.json"),
    "truncated images.npy (B2)": (
        lambda d: (d / "images.npy").write_bytes((d / "images.npy").read_bytes()[:1000]),
        "images.npy"),
    "object-dtype actions.npy (B2)": (lambda d: _object_npy(d / "actions.npy", (10, 4)),
                                      "actions.npy"),
    "NaN in velocity.npy (B3)": (lambda d: _rewrite(d / "velocity.npy", _nan_at((3, 1))),
                                 "velocity.npy"),
    "inf in rewards.npy": (lambda d: _rewrite(d / "rewards.npy", lambda a: a * np.inf),
                           "rewards.npy"),
    "float64 rotation.npy": (lambda d: _rewrite(d / "rotation.npy",
                                                lambda a: a.astype(np.float64)), "rotation.npy"),
    "actions.npy one step short": (lambda d: _rewrite(d / "actions.npy", lambda a: a[:-1]),
                                   "actions.npy"),
    "rewards.npy missing": (lambda d: (d / "rewards.npy").unlink(), "rewards.npy"),
}


@pytest.mark.parametrize("fault", list(EPISODE_FAULTS))
def test_a_corrupt_episode_stops_training_before_the_workdir_is_made(store, tmp_path, fault):
    damage, file = EPISODE_FAULTS[fault]
    damage(store / VICTIM)
    workdir = tmp_path / "run"
    with pytest.raises(training.USER_ERRORS) as error:
        training.train_and_evaluate(tiny_config(store, steps=2), workdir)
    assert_one_line_error(error.value, VICTIM, file, "collect.py --validate")
    assert not workdir.exists()
    # --validate names it too
    report = episode_store.validate_store(store)
    assert list(report["corrupt"]) == [VICTIM] and len(report["valid"]) == 3
    record(f"train: {fault}", "refused in one line naming the file; no workdir")


def test_train_py_on_a_corrupt_store_is_one_line(store, tmp_path):
    (store / VICTIM / "meta.json").write_text("{garbage")
    _object_npy(store / "episode_00002" / "actions.npy", (10, 4))
    workdir = tmp_path / "run"
    proc = run("train.py", *TRAIN_ARGS, f"--config.data.store={store}", "--workdir", workdir)
    assert_one_line(proc, "train.py: error:", VICTIM, "meta.json", "1 more corrupt",
                    "episode_00002", "collect.py --validate")
    assert not workdir.exists()
    record("train.py: garbage meta.json + object-dtype actions.npy (B1, B2)",
           "one line naming both episodes; no workdir")


# --- configs that do not fit the data (B5, B6) -----------------------------------------------------

def test_image_shape_that_does_not_fit_the_data_is_refused_and_the_fix_runs(store, tmp_path):
    workdir = tmp_path / "run"
    config = tiny_config(store, steps=1, eval_every=1, checkpoint_every=1, max_eval_batches=1)
    config.model.image_shape = (64, 64, 3)
    with pytest.raises(input_pipeline.DataError) as error:
        training.train_and_evaluate(config, workdir)
    assert_one_line_error(error.value, "episode_00000", "24x32x3",
                          '--config.model.image_shape="(24, 32, 3)"')
    assert not workdir.exists()
    # the corrected rerun is not refused
    training.train_and_evaluate(tiny_config(store, steps=1, eval_every=1, checkpoint_every=1,
                                            max_eval_batches=1), workdir)
    assert checkpoints.has_checkpoint(workdir)
    config.model.image_shape = (64, 64)
    with pytest.raises(training.ConfigError) as error:
        training.train_and_evaluate(config, tmp_path / "other")
    assert_one_line_error(error.value, "model.image_shape")
    assert not (tmp_path / "other").exists()
    record("train: model.image_shape=(64,64,3) on 24x32 data (B6)",
           "one line naming the episode and the field; no workdir; the fix runs")
    record("train: model.image_shape=(64,64)", "one line naming the field; no workdir")


@pytest.mark.parametrize("fault", ["missing config file", "unknown config field",
                                   "store is a file"])
def test_train_py_bad_config_is_one_line(tmp_path, fault):
    workdir = tmp_path / "run"
    afile = tmp_path / "afile"
    afile.write_text("not a store")
    args = {"missing config file": ["--config", "configs/nonexistent.py"],
            "unknown config field": ["--config.nosuch=1"],
            "store is a file": [*TRAIN_ARGS, f"--config.data.store={afile}"]}[fault]
    needles = {"missing config file": ("configs/nonexistent.py",),
               "unknown config field": ("unknown config field", "nosuch"),
               "store is a file": (str(afile), "is a file")}[fault]
    proc = run("train.py", *args, "--workdir", workdir)
    assert_one_line(proc, "train.py: error:", *needles)
    assert not workdir.exists()
    record(f"train.py: {fault} (B5)", "one line naming it; no workdir")


# --- a non-finite loss during training (B3) -------------------------------------------------------

def _nan_after(steps: int):
    """A train_iterator whose batches turn NaN from the `steps`+1-th on (the store's check
    passed: this is divergence as the loop sees it)."""
    real = input_pipeline.train_iterator

    class Iterator:
        def __init__(self, config, source):
            self.inner, self.count = real(config, source), 0

        def __next__(self):
            batch = dict(next(self.inner))
            self.count += 1
            if self.count > steps:
                batch["velocity"] = np.full_like(batch["velocity"], np.nan)
            return batch

        def get_state(self):
            return self.inner.get_state()

        def set_state(self, state):
            self.inner.set_state(state)

    return Iterator


def _saved_params_finite(workdir: Path) -> list[int]:
    """The steps of the full checkpoints, each checked finite (and the best one)."""
    steps = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    for which in ("latest", "best"):
        _, variables = checkpoints.load_for_inference(workdir, which)
        assert checkpoints.nonfinite_leaves(variables)[0] == []
    return steps


def test_a_non_finite_loss_stops_before_a_checkpoint_is_saved(store, tmp_path, monkeypatch):
    monkeypatch.setattr(input_pipeline, "train_iterator", _nan_after(5))
    workdir = tmp_path / "run"
    config = tiny_config(store, steps=10, checkpoint_every=2, eval_every=2, log_every=1,
                         max_eval_batches=1)
    with pytest.raises(training.NonFiniteError) as error:
        training.train_and_evaluate(config, workdir)
    assert_one_line_error(error.value, "at step 6", "stopped before saving it",
                          "last full checkpoint is step 4", "new --workdir")
    assert _saved_params_finite(workdir) == [2, 4]  # nothing of step 6 or later
    record("train: the loss turns NaN at step 6 (B3)",
           "stopped at step 6 in one line; checkpoints 2 and 4 finite, none after")

    # Before the first checkpoint: the workdir takes the corrected config.
    monkeypatch.setattr(input_pipeline, "train_iterator", _nan_after(0))
    fresh = tmp_path / "fresh"
    config = tiny_config(store, steps=4, checkpoint_every=4, eval_every=4, log_every=1,
                         max_eval_batches=1)
    with pytest.raises(training.NonFiniteError) as error:
        training.train_and_evaluate(config, fresh)
    assert_one_line_error(error.value, "at step 1", "no full checkpoint was saved",
                          f"the same --workdir {fresh}")
    assert not checkpoints.has_any_checkpoint(fresh)
    monkeypatch.undo()
    config.optim.learning_rate = 1e-3  # what the message says to do
    training.train_and_evaluate(config, fresh)
    assert _saved_params_finite(fresh) == [4]
    record("train: the loss is NaN at step 1, before any checkpoint",
           "one line; the corrected rerun in the same workdir trains")


# --- damaged checkpoints (B4 and the truncated _METADATA) -------------------------------------------

@pytest.fixture(scope="module")
def trained(clean_store, tmp_path_factory):
    """(6 steps with checkpoints 2, 4, 6; the same run straight to 8)."""
    base = tmp_path_factory.mktemp("trained")
    config = tiny_config(clean_store, steps=6, checkpoint_every=2, eval_every=4, log_every=1,
                         max_eval_batches=1)
    training.train_and_evaluate(config, base / "six")
    config.train.steps = 8
    training.train_and_evaluate(config, base / "straight")
    return base / "six", base / "straight", config


def _largest(directory: Path) -> Path:
    return max((p for p in directory.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


CHECKPOINT_FAULTS = {
    "truncated array chunk (B4)": lambda d: os.truncate(_largest(d / "state"), 100),
    "truncated state/_METADATA": lambda d: os.truncate(d / "state" / "_METADATA", 10),
    "flipped byte in an array chunk": lambda d: _flip_byte(_largest(d / "state")),
    "data/metadata deleted": lambda d: (d / "data" / "metadata").unlink(),
    "truncated _CHECKPOINT_METADATA": lambda d: os.truncate(d / "_CHECKPOINT_METADATA", 10),
}


def _same_run(a: Path, b: Path) -> None:
    """Bit-identical latest and best parameters and the same metrics (timing aside)."""
    for which in ("latest", "best"):
        jax.tree.map(np.testing.assert_array_equal,
                     checkpoints.load_for_inference(a, which)[1],
                     checkpoints.load_for_inference(b, which)[1])
    strip = lambda records: [{k: v for k, v in r.items() if not k.startswith("perf/")}  # noqa: E731
                             for r in records]
    assert (strip(metrics_lib.read_metrics(a / metrics_lib.METRICS_FILE))
            == strip(metrics_lib.read_metrics(b / metrics_lib.METRICS_FILE)))


@pytest.mark.parametrize("fault", list(CHECKPOINT_FAULTS))
def test_resume_skips_a_damaged_latest_checkpoint(trained, tmp_path, fault, caplog):
    six, straight, config = trained
    workdir = Path(shutil.copytree(six, tmp_path / "run"))
    CHECKPOINT_FAULTS[fault](workdir / "checkpoints" / "6")
    damaged = tree_files(workdir / "checkpoints" / "6")
    with caplog.at_level("WARNING"):
        training.train_and_evaluate(config, workdir)
    said = [r.getMessage() for r in caplog.records if "moved aside" in r.getMessage()]
    assert len(said) == 1 and "\n" not in said[0], said
    assert "checkpoints/6" in said[0] and "6.corrupt" in said[0] and "checkpoints/4" in said[0]
    # never deleted: the damaged checkpoint lies beside, as it was
    assert tree_files(workdir / "checkpoints" / "6.corrupt") == damaged
    _same_run(workdir, straight)
    record(f"resume: {fault} in the latest checkpoint",
           "one line; moved aside to 6.corrupt; resumed from 4; bit-identical to a straight run")


def test_no_intact_checkpoint_is_one_line_and_nothing_is_deleted(trained, tmp_path):
    six, _, config = trained
    workdir = Path(shutil.copytree(six, tmp_path / "run"))
    for step in (2, 4, 6):
        os.truncate(_largest(workdir / "checkpoints" / str(step) / "state"), 100)
    before = {p.name: tree_files(p) for p in (workdir / "checkpoints").iterdir()}
    with pytest.raises(checkpoints.CheckpointError) as error:
        training.train_and_evaluate(config, workdir)
    assert_one_line_error(error.value, "6.corrupt, 4.corrupt, 2.corrupt",
                          "rerun the same command to start the run over")
    after = {p.name: tree_files(p) for p in (workdir / "checkpoints").iterdir()}
    assert after == {f"{name}.corrupt": files for name, files in before.items()}
    record("resume: every checkpoint damaged", "one line; all moved aside, none deleted")


@pytest.mark.slow
def test_train_py_resumes_past_a_truncated_checkpoint_in_one_line(trained, tmp_path):
    six, straight, _ = trained
    workdir = Path(shutil.copytree(six, tmp_path / "run"))
    os.truncate(_largest(workdir / "checkpoints" / "6" / "state"), 100)
    proc = run("train.py", *TRAIN_ARGS, f"--config.data.store={trained[2].data.store}",
               "--config.train.steps=8", "--config.train.checkpoint_every=2",
               "--config.train.eval_every=4", "--config.train.log_every=1",
               "--config.train.max_eval_batches=1", "--workdir", workdir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and "Event loop" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert all(re.match(r"[IW]\d{4} ", line) for line in lines), proc.stderr
    assert len([line for line in lines if "moved aside" in line]) == 1
    assert (workdir / "checkpoints" / "6.corrupt").is_dir()
    record("train.py: truncated array chunk in the latest checkpoint (B4)",
           "exit 0; one warning line instead of 261 lines of tracebacks")


# --- checkpoints evaluation refuses (B3: a NaN model driven without a word) ----------------------

def _nan_workdir(path: Path, task: str) -> Path:
    """A workdir whose best checkpoint holds a tiny model with one NaN parameter array."""
    from jaxkart import planner

    config = default.get_config()
    config.task = task
    init = models.init_variables if task == "dt" else planner.init_planner_variables
    variables = jax.device_get(init(config.model, jax.random.PRNGKey(0)))
    leaves, treedef = jax.tree.flatten(variables["params"])
    leaves[0] = np.full_like(leaves[0], np.nan)
    variables = dict(variables, params=jax.tree.unflatten(treedef, leaves))
    saver = checkpoints.Checkpoints(path)
    saver.save_best(1, variables, config, 1.0)
    saver.wait()
    saver.close()
    return path


@pytest.mark.parametrize("kind", ["dt", "planner"])
def test_evaluation_refuses_non_finite_parameters(tmp_path, kind):
    workdir = _nan_workdir(tmp_path / "run", kind)
    spec = proto.parse_controller(f"{kind}:{workdir}")
    check = {"dt": checks.check_dt, "planner": checks.check_planner}[kind]
    with pytest.raises(proto.EvaluationError) as error:
        check(spec, proto.Protocol())
    assert_one_line_error(error.value, "non-finite parameters", "1 of", str(workdir),
                          "train.py")
    record(f"evaluate: a {kind} checkpoint with NaN parameters (B3)",
           "refused in one line before anything is written")


def test_evaluate_py_refuses_a_nan_or_damaged_checkpoint(tmp_path):
    workdir = _nan_workdir(tmp_path / "run", "dt")
    out = tmp_path / "out"
    proc = run("evaluate.py", "--controllers", f"dt:{workdir}", "--out", out)
    assert_one_line(proc, "evaluate.py: error:", "non-finite parameters")
    assert not out.exists()
    os.truncate(_largest(workdir / "best" / "1" / "variables"), 100)
    with pytest.raises(proto.EvaluationError) as error:
        checks.check_dt(proto.parse_controller(f"dt:{workdir}"), proto.Protocol())
    assert_one_line_error(error.value, "is damaged", "bytes")
    record("evaluate.py: a DT checkpoint with NaN parameters (B3)", "one line; nothing written")
    record("evaluate: a damaged best checkpoint", "one line naming the file")


# --- evaluate.py flags (the weak rows) ---------------------------------------------------------

@pytest.mark.parametrize("flag,needle", [(("--laps", 0), "--laps"),
                                         (("--workers", -1), "--workers"),
                                         (("--difficulty", 9), "--difficulty"),
                                         (("--base_seed", -1), "--base_seed")])
def test_evaluate_py_bad_flags_are_refused_before_anything_is_written(tmp_path, flag, needle):
    out = tmp_path / "out"
    proc = run("evaluate.py", "--controllers", "coach", "--out", out, *flag)
    assert_one_line(proc, "evaluate.py: error:", needle)
    assert not out.exists()  # no evaluation.json to block the corrected run
    record(f"evaluate.py {' '.join(map(str, flag))} (weak)", "one line naming the flag; "
           "nothing written")


def test_evaluate_py_garbage_evaluation_json_is_named(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "evaluation.json").write_text("{garbage")
    before = tree_files(out)
    proc = run("evaluate.py", "--controllers", "coach", "--out", out)
    assert_one_line(proc, "evaluate.py: error:", str(out / "evaluation.json"))
    assert tree_files(out) == before
    record("evaluate.py: garbage evaluation.json", "one line naming it; nothing touched")


# --- collect.py: flags, configs, stores (B5, B7, B8 and the weak rows) ------------------------------

# Enough episodes that the job still has work left at its fifth kill (16 were sometimes all
# done by then on a quiet machine).
SCHEDULE = ("[dict(controller='coach', drift=True, noise_level=0.0, episodes=6), "
            "dict(controller='coach', drift=False, noise_level=1.0, episodes=6), "
            "dict(controller='ai', episodes=6), "
            "dict(controller='coach', drift=True, noise_level=0.5, episodes=6)]")
EPISODES = 24


def collect_config(tmp_path: Path, store: Path, max_steps: int = 60) -> Path:
    """A 24-episode unrendered collection config file (config flags cannot set lists)."""
    path = tmp_path / f"collect_{max_steps}.py"
    path.write_text("from configs import collect_small\n"
                    "def get_config():\n"
                    "    c = collect_small.get_config()\n"
                    f"    c.store = {str(store)!r}\n"
                    f"    c.max_steps = {max_steps}\n"
                    "    c.render = False\n"
                    "    c.workers = 2\n"
                    f"    c.schedule = {SCHEDULE}\n"
                    "    return c\n")
    return path


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """(the store of an uninterrupted 24-episode collection, its config file)."""
    base = tmp_path_factory.mktemp("collected")
    config = collect_config(base, base / "store")
    proc = run("collect.py", "--config", config, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return base / "store", config


@pytest.mark.parametrize("fault", ["unknown config field", "missing config file",
                                   "store is a file", "unknown track", "max_steps=0",
                                   "difficulty=9", "workers=-1"])
def test_collect_py_bad_config_is_one_line_and_writes_nothing(tmp_path, fault):
    store = tmp_path / "store"
    afile = tmp_path / "afile"
    afile.write_text("not a store")
    config = collect_config(tmp_path, store)
    args, needles = {
        "unknown config field": (["--config.nosuch=1"], ("unknown config field", "nosuch")),
        "missing config file": (["--config", "configs/nonexistent.py"],
                                ("configs/nonexistent.py",)),
        "store is a file": (["--config", config, f"--config.store={afile}"],
                            (str(afile), "is a file")),
        "unknown track": (["--config", config, "--config.track=nosuchtrack"],
                          ("nosuchtrack", "config.track", "lighthouse")),
        "max_steps=0": (["--config", config, "--config.max_steps=0"], ("config.max_steps",)),
        "difficulty=9": (["--config", config, "--config.difficulty=9"], ("config.difficulty",)),
        "workers=-1": (["--config", config, "--config.workers=-1"], ("config.workers",)),
    }[fault]
    start = time.monotonic()
    proc = run("collect.py", *args)
    assert_one_line(proc, "error:", *needles)
    assert time.monotonic() - start < 60  # no game started (the track came from the assets)
    assert not store.exists() and afile.read_text() == "not a store"
    row = {"unknown config field": "B5", "missing config file": "B5", "store is a file": "B5",
           "unknown track": "B8"}.get(fault, "weak")
    record(f"collect.py: {fault} ({row})", "one line naming it; no game started; nothing "
           "written")


@pytest.mark.game
def test_collect_garbage_collection_json_is_named(collected, tmp_path):
    clean, config = collected
    store = Path(shutil.copytree(clean, tmp_path / "store"))
    (store / "collection.json").write_text("")
    before = tree_files(store)
    proc = run("collect.py", "--config", config, f"--config.store={store}")
    assert_one_line(proc, "error:", str(store / "collection.json"), "delete it")
    validate = run("collect.py", "--validate", store)
    assert_one_line(validate, "error:", str(store / "collection.json"))
    assert tree_files(store) == before
    record("collect.py: garbage collection.json (B7)", "one line naming the file")
    record("collect.py --validate: garbage collection.json (B7)", "one line naming the file")


@pytest.mark.game
def test_collect_refuses_a_store_with_corrupt_episodes(collected, tmp_path):
    clean, config = collected
    store = Path(shutil.copytree(clean, tmp_path / "store"))
    (store / "episode_00003" / "meta.json").write_text("{garbage")
    _rewrite(store / "episode_00009" / "velocity.npy", _nan_at((5, 0)))
    before = tree_files(store)
    proc = run("collect.py", "--config", config, f"--config.store={store}")
    assert_one_line(proc, "error:", "2 corrupt", "episode_00003", "episode_00009",
                    "velocity.npy", "--validate")
    assert tree_files(store) == before
    # moved out, they are collected again, as they were
    for name in ("episode_00003", "episode_00009"):
        shutil.rmtree(store / name)
    proc = run("collect.py", "--config", config, f"--config.store={store}")
    assert proc.returncode == 0 and f"{EPISODES - 2} done, 2 to run" in proc.stdout, (
        proc.stderr[-3000:])
    _same_store(store, clean)
    record("collect.py: a store with 2 corrupt episodes (weak)",
           "one line naming both; recollected identically once moved out")


@pytest.mark.game
def test_collect_store_without_collection_json(collected, tmp_path):
    clean, config = collected
    store = Path(shutil.copytree(clean, tmp_path / "store"))
    (store / "collection.json").unlink()
    before = tree_files(store)
    other = collect_config(tmp_path, store, max_steps=70)
    proc = run("collect.py", "--config", other)
    assert_one_line(proc, "error:", "no collection.json", "max_steps=60")
    assert tree_files(store) == before
    proc = run("collect.py", "--config", config, f"--config.store={store}")
    assert proc.returncode == 0 and f"{EPISODES} done, 0 to run" in proc.stdout, (
        proc.stderr[-3000:])
    assert (json.loads((store / "collection.json").read_text())
            == json.loads((clean / "collection.json").read_text()))
    record("collect.py: a store without collection.json, another schedule (weak)",
           "one line naming the episode and field; the same schedule adopts the store")


@pytest.mark.game
def test_validate_flags_a_schedule_of_max_steps_0(collected, tmp_path):
    clean, _ = collected
    store = Path(shutil.copytree(clean, tmp_path / "store"))
    schedule = json.loads((store / "collection.json").read_text())
    schedule["race"]["max_steps"] = 0
    (store / "collection.json").write_text(json.dumps(schedule))
    proc = run("collect.py", "--validate", store)
    assert_one_line(proc, "error:", "max_steps=0")
    record("collect.py --validate: a store collected with max_steps=0 (weak)",
           "not called valid: one line")


# --- kill -9 ---------------------------------------------------------------------------------------

class Job:
    """A command run in the background; its output lines are read as they come."""

    def __init__(self, args):
        self.proc = subprocess.Popen([sys.executable, *map(str, args)], cwd=ROOT, env=_env(),
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: queue.Queue = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, pattern: str, count: int = 1, timeout: float = 300) -> bool:
        """Waits for `count` more lines matching `pattern`; False if the job ended first."""
        deadline = time.monotonic() + timeout
        while count > 0:
            try:
                line = self.lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                raise AssertionError(f"timed out waiting for {pattern!r}: "
                                     f"{''.join(self.output)[-2000:]}") from None
            if line is None:
                self.lines.put(None)
                return False
            self.output.append(line)
            count -= bool(re.search(pattern, line))
        return True

    def kill(self) -> bool:
        """kill -9 (True if it was still running)."""
        alive = self.proc.poll() is None
        if alive:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        time.sleep(0.5)  # its workers die with it (parent-death signal)
        return alive

    def kill_worker(self) -> bool:
        """kill -9 of one of its worker processes (the pool's spawn_main children)."""
        pids = subprocess.run(["pgrep", "-P", str(self.proc.pid), "-f", "spawn_main"],
                              capture_output=True, text=True).stdout.split()
        if not pids:
            return False
        os.kill(int(pids[0]), signal.SIGKILL)
        return True

    def finish(self, timeout: float = 600) -> int:
        """Waits for the job to end; its exit code (self.output holds all it printed)."""
        self.proc.wait(timeout=timeout)
        while (line := self.lines.get(timeout=60)) is not None:
            self.output.append(line)
        self.lines.put(None)
        return self.proc.returncode


def kill_points(job_args, line: str, header: str, check) -> list[str]:
    """kill -9 at five points of a job rerun after each: during start-up (a random delay after
    its header), as an item is written, a random delay after one, a worker mid-item (the job
    goes on), and the job at the item after that; `check()` after each. Returns the kills made
    (a point the job had already passed, finished, is not counted)."""
    kills = []
    for point in range(4):
        job = Job(job_args)
        if point == 0:
            job.wait_for(header)
            delay = RNG.uniform(0.0, 1.0)
            time.sleep(delay)
            what = f"the job, {delay:.2f} s into its start-up (workers starting their games)"
        else:
            job.wait_for(line)
            what = "the job, as a worker reported a finished item"
        if point == 2:
            delay = RNG.uniform(0.0, 0.5)
            time.sleep(delay)
            what = f"the job, {delay:.2f} s after a finished item (others mid-way)"
        if point == 3:  # a worker first, then the job itself at its next item
            if job.kill_worker():
                kills.append("a worker mid-item (the job redoes its item)")
            job.wait_for(line)
            what = "the job, at the first item after the worker's death"
        if job.kill():
            kills.append(what)
        check()
    return kills


def _same_store(store: Path, reference: Path) -> None:
    """The same episodes, array for array and meta for meta."""
    names = episode_store.finished_episode_names(reference)
    assert episode_store.finished_episode_names(store) == names
    for name in names:
        a, b = episode_store.Episode.open(store / name), episode_store.Episode.open(reference / name)
        assert a.meta == b.meta, name
        for key in a.meta["arrays"]:
            np.testing.assert_array_equal(a.array(key), b.array(key), err_msg=f"{name} {key}")


@pytest.mark.game
@pytest.mark.slow
def test_collection_killed_at_five_points_ends_as_an_uninterrupted_one(collected, tmp_path):
    reference, _ = collected
    store = tmp_path / "store"
    config = collect_config(tmp_path, store)
    kept = {}

    def check():
        report = episode_store.validate_store(store)  # a reader sees whole episodes only
        assert not report["corrupt"], report["corrupt"]
        for name in report["valid"]:
            kept.setdefault(name, os.stat(store / name / "meta.json").st_ino)

    kills = kill_points(["collect.py", "--config", config], r"^  episode_\d+:", r"^collect: ",
                        check)
    assert len(kills) >= 5
    finished = len(kept)
    assert 1 <= finished < EPISODES, "killed part-way"
    job = Job(["collect.py", "--config", config])
    assert job.finish() == 0, "".join(job.output)[-3000:]
    report = episode_store.validate_store(store)
    assert len(report["valid"]) == EPISODES and not report["partial"]
    assert {name: os.stat(store / name / "meta.json").st_ino for name in kept} == kept
    _same_store(store, reference)
    for what in kills:
        record(f"collect: kill -9 of {what}", "resumed; 0 episodes lost, duplicated or "
               "partial; the store equals an uninterrupted one")


TRAIN_STEPS = 60


def _latest_step(workdir: Path) -> int:
    directory = workdir / "checkpoints"
    steps = [int(p.name) for p in directory.iterdir() if p.name.isdigit()] \
        if directory.is_dir() else []
    return max(steps, default=0)


def _metrics_step(workdir: Path) -> int:
    path = workdir / metrics_lib.METRICS_FILE
    if not path.exists():
        return 0
    return max((r["step"] for r in metrics_lib.read_metrics(path)), default=0)


@pytest.mark.slow
def test_training_killed_at_five_points_ends_bit_identical(clean_store, tmp_path):
    args = ["train.py", *TRAIN_ARGS, f"--config.data.store={clean_store}",
            f"--config.train.steps={TRAIN_STEPS}", "--config.train.checkpoint_every=4",
            "--config.train.eval_every=20", "--config.train.log_every=1",
            "--config.train.max_eval_batches=1"]
    straight = tmp_path / "straight"
    job = Job([*args, "--workdir", straight])
    assert job.finish() == 0, "".join(job.output)[-3000:]

    workdir = tmp_path / "killed"
    kills = []
    for point in range(5):
        # past the last step any run logged (a resumed run redoes those after its checkpoint)
        target = _metrics_step(workdir) + int(RNG.integers(1, 7))
        job = Job([*args, "--workdir", workdir])
        if point == 0:  # during start-up: the data's checks, compilation, the first steps
            job.wait_for(r"memory allocator")  # its imports are done
            delay = RNG.uniform(0.0, 1.0)
            time.sleep(delay)
            what = f"train.py {delay:.2f} s after its imports (checks, compilation)"
        else:  # a random number of steps on
            deadline = time.monotonic() + 300
            while _metrics_step(workdir) < target and job.proc.poll() is None:
                assert time.monotonic() < deadline, "".join(job.output)[-3000:]
                time.sleep(0.01)
            what = (f"train.py at step {_metrics_step(workdir)} "
                    f"(checkpoints every 4 steps, saved asynchronously)")
        if job.kill():
            kills.append(what)
    assert len(kills) >= 5
    assert _latest_step(workdir) < TRAIN_STEPS, "killed part-way"
    job = Job([*args, "--workdir", workdir])
    assert job.finish() == 0, "".join(job.output)[-3000:]
    _same_run(workdir, straight)
    for what in kills:
        record(f"train: kill -9 of {what}", "resumed; bit-identical parameters and metrics to "
               "an uninterrupted run")


def test_finished_files_leave_out_a_killed_writes_temporary(tmp_path):
    runs = tmp_path / "runs" / "coach"
    fileio.write_json(runs / "run_0000.json", {"steps": 600})
    tmp = fileio.temporary_path(runs / "run_0001.json")
    tmp.write_text('{"steps": 601}')  # whole, but killed before its rename
    assert tmp.name.endswith(".json") and tmp.name.startswith(".")
    assert fileio.finished_files(tmp_path, "*.json") == [runs / "run_0000.json"]
    assert fileio.finished_files(tmp_path / "absent", "*.json") == []
    from jaxkart.evaluation.compare import read_records
    assert list(read_records(tmp_path)) == ["coach/run_0000.json"]


@pytest.mark.game
@pytest.mark.slow
def test_evaluation_killed_at_five_points_keeps_its_runs(tmp_path):
    runs = 10  # enough items that the job is still going at the fifth kill point
    items = 2 * (runs + 1)  # the unperturbed run too
    args = ["evaluate.py", "--controllers", "coach,coach_drift", "--runs", runs,
            "--max_steps", 60, "--workers", 2]
    straight = tmp_path / "straight"
    job = Job([*args, "--out", straight])
    assert job.finish() == 0, "".join(job.output)[-3000:]

    out = tmp_path / "killed"
    kept = {}

    def check():
        # a kill between a run's write and its rename leaves a hidden temporary; the runs
        # themselves are whole
        for path in fileio.finished_files(out / "runs", "*.json"):
            assert episodes.read_record(path) is not None, path
            kept.setdefault(str(path), (path.stat().st_ino, path.stat().st_mtime_ns))

    kills = kill_points([*args, "--out", out], r"^  \S.* \(seed \d+", r"^evaluate: ", check)
    assert len(kills) >= 5
    assert 1 <= len(kept) < items, "killed part-way"
    job = Job([*args, "--out", out])
    assert job.finish() == 0, "".join(job.output)[-3000:]
    # finished runs were kept as they were, not redone
    assert {p: (Path(p).stat().st_ino, Path(p).stat().st_mtime_ns) for p in kept} == kept
    assert not list((out / "runs").rglob(".*.tmp*")), "the rerun cleans up the temporaries"
    from jaxkart.evaluation.compare import comparable

    def records(directory):
        return {str(p.relative_to(directory)): comparable(json.loads(p.read_text()))
                for p in fileio.finished_files(directory / "runs", "*.json")}

    assert records(out) == records(straight) and len(records(out)) == items
    summary = [json.loads((d / "summary.json").read_text()) for d in (out, straight)]
    assert summary[0]["table"] == summary[1]["table"]
    assert summary[0]["paired"] == summary[1]["paired"]
    for what in kills:
        record(f"evaluate: kill -9 of {what}", "resumed; finished runs kept; the same records "
               "and tables as an uninterrupted evaluation")
