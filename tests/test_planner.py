"""The aim-point planner: its loss, flips, training (the loss falls), bit-identical resume,
loading for inference, the `planner:` evaluation controller and its errors, and a short
evaluation in the real game. Tiny models on synthetic 96x128 episodes (aim points computed from
the images, see conftest.synthetic_aim_points)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import synthetic_aim_points, write_synthetic_store
from test_evaluate import assert_one_line_error, evaluate_py, table_rows

from configs import planner as planner_config
from jaxkart import checkpoints, episode_store, input_pipeline, planner, training
from jaxkart import metrics as metrics_lib
from jaxkart.evaluation import checks
from jaxkart.evaluation import protocol as proto


def tiny_config(store, **train):
    """configs/planner.py:runlocal on `store`, batch 4, no progress bar."""
    config = planner_config.get_config("runlocal")
    config.data.store = str(store)
    config.data.batch_size = 4
    config.optim.learning_rate = 3e-3
    config.train.progress_bar = False
    config.train.update(train)
    return config


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """4 episodes of 10-16 steps (3 train, 1 validation), 96x128 frames, with aim points."""
    return write_synthetic_store(tmp_path_factory.mktemp("planner") / "store", num_episodes=4,
                                 min_steps=10, max_steps=16, seed=3)


@pytest.fixture(scope="module")
def workdir(store, tmp_path_factory):
    """A tiny planner trained for 4 steps (best and latest checkpoints at 2 and 4)."""
    path = tmp_path_factory.mktemp("planner_run") / "planner"
    training.train_and_evaluate(tiny_config(store, steps=4, eval_every=2, checkpoint_every=2,
                                            log_every=1), path)
    return path


def test_configs():
    paper = planner_config.get_config()
    assert paper.task == "planner" and paper.model.encoder_channels == (16, 32, 64, 128)
    assert paper.model.image_embed_dim == 128 and paper.data.horizontal_flip
    local = planner_config.get_config("runlocal")
    assert local.model.encoder_channels == (4, 8, 8, 8) and local.train.steps == 20
    training.validate_config(local)
    local.model.frozen_encoder = True
    with pytest.raises(training.ConfigError, match="planner trains the encoder"):
        training.validate_config(local)


def test_loss_and_flip_of_frames_with_aim_points(store):
    rng = np.random.default_rng(0)
    aim, target = rng.uniform(-1, 1, (5, 2)), rng.uniform(-1, 1, (5, 2))
    mask = np.array([True, True, False, True, False])
    sums, count = training.planner_loss_sums(
        jnp.asarray(aim, jnp.float32),
        {"aim_points": jnp.asarray(target, jnp.float32), "mask": jnp.asarray(mask)})
    assert float(count) == 3
    np.testing.assert_allclose(float(sums["aim"]),
                               np.mean((aim - target) ** 2, axis=1)[mask].sum(), rtol=1e-5)

    config = tiny_config(store)
    splits = input_pipeline.create_splits(config)
    example = splits.train[3]
    assert set(example) == {"images", "aim_points", "mask"}
    assert example["aim_points"].dtype == np.float32 and example["aim_points"].shape == (2,)
    ref, t = splits.train.episodes[0], 3
    stored = episode_store.Episode.open(ref.path).array("aim_points")[t]
    np.testing.assert_array_equal(example["aim_points"], stored)
    # A mirrored frame's aim point is mirrored: x changes sign (the synthetic aim points are
    # computed so that this holds exactly), y stays.
    flip = input_pipeline.HorizontalFlip()
    flipped = next(flip.random_map(example, np.random.default_rng(s))
                   for s in range(20) if np.random.default_rng(s).random() < 0.5)
    np.testing.assert_array_equal(flipped["images"], example["images"][:, ::-1])
    np.testing.assert_allclose(flipped["aim_points"], example["aim_points"] * [-1, 1])
    np.testing.assert_allclose(synthetic_aim_points(np.stack([example["images"][:, ::-1]])),
                               synthetic_aim_points(np.stack([example["images"]])) * [-1, 1],
                               atol=1e-6)
    # Worker processes get a copy of the source: it keeps giving aim points.
    copy = input_pipeline.FrameSource.__new__(input_pipeline.FrameSource)
    copy.__setstate__(splits.train.__getstate__())
    assert "aim_points" in copy[0]
    assert "aim_points" not in input_pipeline.FrameSource(splits.train.episodes)[0]


def test_episodes_without_aim_points_are_refused(tmp_path):
    store = write_synthetic_store(tmp_path / "store", num_episodes=2, min_steps=4, max_steps=4)
    for name in episode_store.finished_episode_names(store)[1:]:
        (store / name / "aim_points.npy").unlink()
        meta = json.loads((store / name / "meta.json").read_text())
        meta["arrays"].remove("aim_points")
        (store / name / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(input_pipeline.DataError, match="has no aim_points.*collect.py"):
        training.train_and_evaluate(tiny_config(store), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_training_lowers_the_loss(store):
    config = tiny_config(store)
    mesh = training.make_mesh(config.num_devices)
    task = training.make_task(config, mesh)
    state, encoder = training.create_train_state(config, task)
    assert encoder is None and set(state.params) == {"encoder", "head"}
    put = training.batch_putter(mesh)
    splits = input_pipeline.create_splits(config)

    def val_loss():
        return training.evaluate(state, task, input_pipeline.eval_batches(
            splits.train, batch_size=config.data.batch_size), put)["loss"]

    iterator = input_pipeline.train_iterator(config, splits.train)
    before = val_loss()  # eval mode, the whole training split
    for _ in range(60):
        state, metrics = training.train_step(state, put(next(iterator)), task)
    after = val_loss()
    assert set(metrics) >= {"loss", "loss_aim", "grad_norm", "learning_rate"}
    assert before > 0.15 and after < 0.5 * before, (before, after)


def test_resume_is_bit_identical_and_loads_for_inference(store, workdir, tmp_path):
    resumed = tmp_path / "resumed"
    training.train_and_evaluate(tiny_config(store, steps=2, eval_every=2, checkpoint_every=2,
                                            log_every=1), resumed)
    config = tiny_config(store, steps=4, eval_every=2, checkpoint_every=2, log_every=1)
    assert training.train_and_evaluate(config, resumed)["step"] == 4  # resumes at 2
    a = checkpoints.load_for_inference(workdir, "latest")[1]
    b = checkpoints.load_for_inference(resumed, "latest")[1]
    jax.tree.map(np.testing.assert_array_equal, a, b)
    timing = ("perf/timesteps_per_s", "perf/steps_per_s")
    strip = lambda records: [{k: v for k, v in r.items() if k not in timing}  # noqa: E731
                             for r in records]
    records = metrics_lib.read_metrics(workdir / metrics_lib.METRICS_FILE)
    assert strip(records) == strip(metrics_lib.read_metrics(resumed / metrics_lib.METRICS_FILE))
    assert {"train/loss_aim", "val/loss", "val/loss_aim"} <= set().union(*records)

    for which in ("best", "latest"):
        loaded, variables = checkpoints.load_for_inference(workdir, which)
        assert loaded.task == "planner"
        images = np.random.default_rng(0).integers(0, 256, (5, 96, 128, 3), dtype=np.uint8)
        aim = np.asarray(planner.predict_aim(variables, images, config=loaded.model))
        assert aim.shape == (5, 2) and np.all(np.abs(aim) <= 1) and np.all(np.isfinite(aim))
    policy = planner.make_planner_fn(loaded, variables, drift=False)
    np.testing.assert_allclose(policy.predict(images[0]), aim[0], rtol=1e-5, atol=1e-6)
    action = policy.act({"image": images[0], "velocity": np.array([3.0, 0, 4.0])})
    assert set(action) == {"steer", "acceleration", "drift", "brake"} and action["drift"] == 0
    with pytest.raises(ValueError, match="trained on"):
        policy.predict(images[0, :48])


def test_planner_controllers_parse_and_check(workdir, tmp_path):
    specs = proto.parse_controllers(
        "planner:runs/p,nd=planner_nodrift:runs/p@latest,coach,dt:runs/full")
    assert [s.name for s in specs] == ["planner:p", "nd", "coach", "dt:full"]
    assert [s.kind for s in specs] == ["planner", "planner", "coach", "dt"]
    assert [s.drift for s in specs[:2]] == [True, False]
    assert specs[0].which == "best" and specs[1].which == "latest"
    assert specs[0].render and specs[0].perturbable
    assert proto.parse_controller("planner_nodrift:a/p@latest").name == "planner_nodrift:p@latest"
    with pytest.raises(proto.EvaluationError, match="@best or @latest"):
        proto.parse_controller("planner:runs/p@newest")
    with pytest.raises(proto.EvaluationError, match="unknown controller 'planner:'"):
        proto.parse_controller("planner:")

    checked = checks.check_planner(proto.parse_controller(f"planner:{workdir}"), proto.Protocol())
    assert checked.checkpoint_step == 2 and checked.image_shape == (96, 128, 3)
    assert checked.describe()["drift"] and checked.describe()["kind"] == "planner"
    latest = checks.check_planner(proto.parse_controller(f"planner:{workdir}@latest"), proto.Protocol())
    assert latest.checkpoint_step == 4
    with pytest.raises(proto.EvaluationError, match="not a Decision Transformer"):
        checks.check_dt(proto.parse_controller(f"dt:{workdir}"), proto.Protocol())
    (tmp_path / "empty").mkdir()
    with pytest.raises(proto.EvaluationError, match="no best checkpoint.*configs/planner.py"):
        checks.check_planner(proto.parse_controller(f"planner:{tmp_path / 'empty'}"), proto.Protocol())


def test_bad_planner_workdir_is_one_line(tmp_path):
    out = tmp_path / "out"
    assert_one_line_error(evaluate_py("--controllers", f"planner:{tmp_path / 'nowhere'}",
                                      "--out", out), "no training workdir",
                          "configs/planner.py")
    assert_one_line_error(evaluate_py("--controllers", "planner:", "--out", out),
                          "unknown controller", "planner")
    assert not out.exists()


@pytest.mark.game
@pytest.mark.slow
def test_planner_runs_the_protocol_in_the_game(workdir, tmp_path):
    out = tmp_path / "eval"
    # Two rendered episodes each (run 0 and the unperturbed lap), 60 steps: 240 steps in all.
    run = evaluate_py("--controllers", f"tiny=planner:{workdir},nd=planner_nodrift:{workdir}",
                      "--runs", 1, "--max_steps", 60, "--out", out)
    assert run.returncode == 0, run.stderr[-3000:]
    markdown = (out / "results.md").read_text()
    assert [r[0] for r in table_rows(markdown, "## Steps")] == ["tiny", "nd"]
    for name in ("tiny", "nd"):
        perturbed, unperturbed = (json.loads((out / "runs" / name / f"{r}.json").read_text())
                                  for r in ("run_0000", "unperturbed"))
        for record in (perturbed, unperturbed):
            assert record["kind"] == "planner" and record["rendered"]
            assert record["steps"] == 60 and record["checkpoint_step"] == 2
        # The coach's start perturbation, cut short by the time limit after the countdown.
        assert perturbed["perturbed"] and perturbed["perturb_start"] >= 40
        assert perturbed["perturb_steps"] == min(len(proto.perturbation(1234)),
                                                 60 - perturbed["perturb_start"])
        assert unperturbed["perturb_steps"] == 0
        # The planner acts: its heuristic's drift is off for nd, and it decides every step
        # but the perturbation's.
        assert record["drift_steps"] is not None
        if name == "nd":
            assert perturbed["drift_steps"] == unperturbed["drift_steps"] == 0
        assert perturbed["distance"] != unperturbed["distance"] or \
            perturbed["return"] != unperturbed["return"]
    controllers = json.loads((out / "evaluation.json").read_text())["controllers"]
    assert controllers["tiny"]["drift"] and not controllers["nd"]["drift"]
    assert controllers["tiny"]["kind"] == "planner"


def test_planner_steer_loss_weighs_errors_as_the_coach_steers():


    aim = jnp.array([[0.05, 0.1], [0.5, 0.0], [0.0, 0.0]])
    batch = {"aim_points": jnp.array([[0.0, 0.1], [0.55, 0.0], [0.3, 0.3]]),
             "mask": jnp.array([True, True, False])}
    sums, count = training.planner_loss_sums(aim, batch, steer_speed=15.0)
    assert float(count) == 2
    np.testing.assert_allclose(float(sums["aim"]), (0.05 ** 2 + 0.05 ** 2) / 2, rtol=1e-5)
    expected = (np.tanh(0.75) - 0.0) ** 2 + (np.tanh(7.5) - np.tanh(8.25)) ** 2
    np.testing.assert_allclose(float(sums["steer"]), expected, rtol=1e-5)
    assert float(sums["steer"]) > 100 * float(sums["aim"])  # the same small error near the centre
    assert "steer" not in training.planner_loss_sums(aim, batch)[0]
