"""Training: losses, padding invariance, overfitting, checkpoints, bit-identical resume,
2-device data parallelism, and `train.py` end to end. All on the real models, tiny sizes.

The in-process tests share one config (and so one compiled train step and eval step).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_IMAGES, save_best_checkpoint, tiny_dt_config, write_synthetic_store

from configs import default
from jaxkart import checkpoints, input_pipeline, models, training
from jaxkart import metrics as metrics_lib

ROOT = Path(__file__).resolve().parents[1]
IMAGES = TINY_IMAGES


tiny_config = tiny_dt_config


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """3 episodes of 10-16 steps (2 train, 1 validation)."""
    return write_synthetic_store(tmp_path_factory.mktemp("training") / "store", num_episodes=3,
                                 min_steps=10, max_steps=16, image_shape=IMAGES, seed=2)


def start(config):
    """(task, state on the mesh, put, splits) of a config, as the loop builds them."""
    mesh = training.make_mesh(config.num_devices)
    task = training.make_task(config, mesh)
    state, _ = training.create_train_state(config, task)
    state = jax.device_put(state, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    return task, state, training.batch_putter(mesh), input_pipeline.create_splits(config)


def test_dt_loss_matches_numpy():
    rng = np.random.default_rng(0)
    b, t = 2, 5
    mask = rng.random((b, t)) < 0.7
    actions = np.stack([rng.uniform(-1, 1, (b, t)), rng.uniform(0, 1, (b, t)),
                        rng.integers(0, 2, (b, t)), rng.integers(0, 2, (b, t))], -1)
    outputs = {"steer": rng.uniform(-1, 1, (b, t)), "acceleration": rng.uniform(0, 1, (b, t)),
               "drift_logit": rng.normal(size=(b, t)), "brake_logit": rng.normal(size=(b, t))}
    sums, count = training.dt_loss_sums(
        {k: jnp.asarray(v, jnp.float32) for k, v in outputs.items()},
        {"actions": jnp.asarray(actions, jnp.float32), "mask": jnp.asarray(mask)},
        ("steer", "drift"))
    assert set(sums) == {"steer", "drift"} and float(count) == mask.sum()
    steer = ((outputs["steer"] - actions[..., 0]) ** 2)[mask].sum()
    p = 1 / (1 + np.exp(-outputs["drift_logit"]))
    y = actions[..., 2]
    drift = (-(y * np.log(p) + (1 - y) * np.log(1 - p)))[mask].sum()
    np.testing.assert_allclose(float(sums["steer"]), steer, rtol=1e-5)
    np.testing.assert_allclose(float(sums["drift"]), drift, rtol=1e-5)


def test_weight_decay_mask_and_schedule():
    params = {"dense": {"kernel": 1, "bias": 2}, "ln": {"scale": 3, "bias": 4},
              "timestep_embed": {"embedding": 5}}
    assert training.weight_decay_mask(params) == {
        "dense": {"kernel": True, "bias": False}, "ln": {"scale": False, "bias": False},
        "timestep_embed": {"embedding": False}}
    config = default.get_config()
    config.optim.warmup_steps = 10
    schedule = training.learning_rate_schedule(config.optim, 100)
    assert float(schedule(0)) == 0 and np.isclose(float(schedule(5)), 0.5e-3)
    assert np.isclose(float(schedule(10)), 1e-3) and np.isclose(float(schedule(99)), 1e-3)
    config.optim.schedule = "cosine"
    cosine = training.learning_rate_schedule(config.optim, 100)
    assert np.isclose(float(cosine(10)), 1e-3) and float(cosine(100)) < 1e-6


@pytest.mark.parametrize("pad_side", ["right", "left"])
def test_what_lies_under_the_mask_changes_no_loss(store, pad_side):
    config = tiny_config(store)
    config.data.pad_side = pad_side
    task, state, put, splits = start(config)
    batch = next(iter(input_pipeline.eval_batches(splits.train, batch_size=2)))
    assert not batch["mask"].all()  # the shorter episode is padded
    rng = np.random.default_rng(0)
    noisy = dict(batch)
    pad = ~batch["mask"]
    for key in ("images", "velocity", "rotation", "actions", "returns_to_go", "timesteps"):
        noise = (rng.integers(0, 256, batch[key].shape) if key == "images" else
                 rng.integers(0, 1000, batch[key].shape) if key == "timesteps" else
                 rng.normal(0, 50, batch[key].shape))
        where = pad.reshape(pad.shape + (1,) * (batch[key].ndim - 2))
        noisy[key] = np.where(where, noise, batch[key]).astype(batch[key].dtype)
    assert not np.array_equal(noisy["images"], batch["images"])

    clean_eval = training.eval_step(state, put(batch), task)
    noisy_eval = training.eval_step(state, put(noisy), task)
    for key in clean_eval:
        np.testing.assert_allclose(noisy_eval[key], clean_eval[key], rtol=1e-5, err_msg=key)
    copy = lambda s: jax.tree.map(jnp.copy, s)  # noqa: E731 - the step donates its input
    clean_state, clean = training.train_step(copy(state), put(batch), task)
    noisy_state, noisy_metrics = training.train_step(copy(state), put(noisy), task)
    for key in clean:  # train mode too: dropout, masked BatchNorm statistics
        np.testing.assert_allclose(noisy_metrics[key], clean[key], rtol=1e-5, err_msg=key)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7),
                 clean_state.params, noisy_state.params)


def test_overfits_a_tiny_dataset(store):
    config = tiny_config(store)
    task, state, put, splits = start(config)
    iterator = input_pipeline.train_iterator(config, splits.train)
    first = None
    for _ in range(150):
        state, metrics = training.train_step(state, put(next(iterator)), task)
        first = first if first is not None else float(metrics["loss"])
    last = float(metrics["loss"])
    assert first > 0.8 and last < 0.1, (first, last)
    assert float(metrics["loss_steer"]) < 0.02


def _params(workdir, which="latest"):
    return checkpoints.load_for_inference(workdir, which)[1]["params"]


def test_resume_is_bit_identical_and_checkpoints_round_trip(store, tmp_path):
    straight = tmp_path / "straight"
    config = tiny_config(store, steps=6, eval_every=3, checkpoint_every=3, log_every=1)
    training.train_and_evaluate(config, straight)

    resumed = tmp_path / "resumed"
    training.train_and_evaluate(tiny_config(store, steps=3, eval_every=3, checkpoint_every=3,
                                            log_every=1), resumed)
    assert checkpoints.Checkpoints(resumed).latest_step() == 3
    result = training.train_and_evaluate(config, resumed)  # same command: resumes at 3
    assert result["step"] == 6

    a, b = _params(straight), _params(resumed)
    jax.tree.map(np.testing.assert_array_equal, a, b)  # bit-identical
    timing = ("perf/timesteps_per_s", "perf/steps_per_s")
    strip = lambda records: [{k: v for k, v in r.items() if k not in timing}  # noqa: E731
                             for r in records]
    records = metrics_lib.read_metrics(straight / metrics_lib.METRICS_FILE)
    assert strip(records) == strip(metrics_lib.read_metrics(resumed / metrics_lib.METRICS_FILE))
    keys = set().union(*records)
    assert {"train/loss", "train/loss_steer", "val/loss", "perf/learning_rate"} <= keys
    assert (straight / metrics_lib.PLOT_FILE).stat().st_size > 0

    # Round trip: the restored state is the saved one, leaf for leaf.
    task, state, _, _ = start(config)
    ckpt = checkpoints.Checkpoints(straight)
    tree = {"state": state._asdict(), "encoder": None}
    restored, data_state, progress = ckpt.restore(checkpoints.abstract_like(tree))
    ckpt.close()
    assert int(restored["state"]["step"]) == 6 and "best_val_loss" in progress
    jax.tree.map(np.testing.assert_array_equal, restored["state"]["params"], a)
    assert json.dumps(data_state)  # the grain iterator state is plain JSON

    loaded_config, variables = checkpoints.load_for_inference(straight, "best")
    assert loaded_config.model.predict == config.model.predict
    model = models.DecisionTransformer(loaded_config.model)
    out = model.apply(variables, models.dummy_batch(loaded_config.model, 1, 4), train=False)
    assert out["steer"].shape == (1, 4)

    # A rerun with a different config is refused and touches nothing.
    before = sorted(p.name for p in straight.rglob("*"))
    changed = tiny_config(store, steps=6, eval_every=3, checkpoint_every=3, log_every=1)
    changed.optim.learning_rate = 1e-2
    with pytest.raises(checkpoints.CheckpointError, match="optim.learning_rate"):
        training.train_and_evaluate(changed, straight)
    assert sorted(p.name for p in straight.rglob("*")) == before


def test_bad_checkpoints_give_clear_errors(store, tmp_path):
    with pytest.raises(checkpoints.CheckpointError, match="no best checkpoint"):
        checkpoints.load_for_inference(tmp_path / "nothing")
    (tmp_path / "not-a-run").mkdir()
    (tmp_path / "not-a-run" / "notes.txt").write_text("mine")
    with pytest.raises(checkpoints.CheckpointError, match="not empty"):
        training.train_and_evaluate(tiny_config(store), tmp_path / "not-a-run")
    expected = {"params": {"dense": {"kernel": np.zeros((2, 3))}}}
    with pytest.raises(checkpoints.CheckpointError, match=r"shape \(3, 3\)"):
        checkpoints.require_same_structure(
            expected, {"params": {"dense": {"kernel": np.zeros((3, 3))}}}, "x")
    ae_config = tiny_config(store)
    ae_config.task = "autoencoder"
    variables = models.init_autoencoder_variables(ae_config.model, jax.random.PRNGKey(0))
    ae_config.model.encoder_channels = (4, 16)  # not what the variables were made with
    wrong = checkpoints.Checkpoints(tmp_path / "wrong")
    wrong.save_best(1, variables, ae_config, 1.0)
    wrong.wait()
    wrong.close()
    with pytest.raises(checkpoints.CheckpointError, match="does not fit the model"):
        checkpoints.load_for_inference(tmp_path / "wrong")
    config = tiny_config(store)
    config.init_from = str(tmp_path / "nothing")
    with pytest.raises(checkpoints.CheckpointError):
        training.train_and_evaluate(config, tmp_path / "fresh")
    assert not (tmp_path / "fresh").exists()


def test_frozen_encoder_trains_on_cached_embeddings(store, tmp_path):
    ae_config = tiny_config(store)
    ae_config.task = "autoencoder"
    ae_variables = models.init_autoencoder_variables(ae_config.model, jax.random.PRNGKey(1))
    ae = checkpoints.Checkpoints(tmp_path / "ae")  # an "autoencoder run": only a best checkpoint
    ae.save_best(1, ae_variables, ae_config, 0.5)
    ae.wait()
    ae.close()

    config = tiny_config(store, steps=2, eval_every=2, checkpoint_every=2)
    config.model.frozen_encoder = True
    config.init_encoder_from = str(tmp_path / "ae")
    config.embedding_cache = "disk"
    workdir = tmp_path / "frozen"
    training.train_and_evaluate(config, workdir)

    episodes = input_pipeline.list_episodes(store)
    encode = jax.jit(lambda v, x: models.encode_images(v, x, config=config.model))
    for ref in episodes:  # the cache holds the AE encoder's eval-mode embeddings
        cached = np.load(workdir / "embeddings" / f"{ref.key}.npy")
        images = np.asarray(input_pipeline.FrameSource([ref]).episode(0).images)
        np.testing.assert_allclose(cached, encode(ae_variables, images), rtol=1e-5, atol=1e-6)

    # The policy's view: the checkpoint carries the frozen encoder, and a DT given images
    # computes what training computed from the cache.
    loaded_config, variables = checkpoints.load_for_inference(workdir, "best")
    jax.tree.map(np.testing.assert_array_equal, variables["params"]["encoder"],
                 ae_variables["params"]["encoder"])
    model = models.DecisionTransformer(loaded_config.model)
    from_cache = input_pipeline.create_splits(config, str(workdir / "embeddings")).val[0]
    from_images = input_pipeline.create_splits(config).val[0]
    batched = lambda e: {k: v[None] for k, v in e.items()}  # noqa: E731
    a = model.apply(variables, batched(from_cache), train=False)
    b = model.apply(variables, batched(from_images), train=False)
    mask = from_images["mask"]
    for key in a:
        np.testing.assert_allclose(np.asarray(a[key])[0][mask], np.asarray(b[key])[0][mask],
                                   rtol=1e-4, atol=1e-5)
    stamp = {p: p.stat().st_mtime_ns for p in (workdir / "embeddings").iterdir()}
    assert training.train_and_evaluate(config, workdir)["step"] == 2  # done: resumes, no-op
    assert {p: p.stat().st_mtime_ns for p in (workdir / "embeddings").iterdir()} == stamp

    # A directory shared by runs: one subdirectory per encoder, filled once, reused by the next.
    shared = tmp_path / "shared_embeddings"
    config.embedding_cache = str(shared)
    training.train_and_evaluate(config, tmp_path / "shared_a")
    (subdir,) = shared.iterdir()
    for ref in episodes:
        np.testing.assert_array_equal(np.load(subdir / f"{ref.key}.npy"),
                                      np.load(workdir / "embeddings" / f"{ref.key}.npy"))
    stamp = {p: p.stat().st_mtime_ns for p in subdir.iterdir()}
    training.train_and_evaluate(config, tmp_path / "shared_b")
    assert {p: p.stat().st_mtime_ns for p in subdir.iterdir()} == stamp


def test_embedding_cache_encodes_an_episode_collected_again_under_its_name(tmp_path):
    store = write_synthetic_store(tmp_path / "store", num_episodes=2, min_steps=20,
                                  max_steps=20, image_shape=IMAGES)
    config = tiny_config(store)
    encoder = models.init_autoencoder_variables(config.model, jax.random.PRNGKey(1))
    encoder = {c: encoder[c]["encoder"] for c in ("params", "batch_stats")}
    cache = tmp_path / "cache"
    refs = input_pipeline.list_episodes(store)
    training.compute_embeddings(refs, encoder, config.model, cache_dir=str(cache))
    before = {r.key: np.load(cache / f"{r.key}.npy") for r in refs}
    stamp = {p: p.stat().st_mtime_ns for p in cache.iterdir()}
    training.compute_embeddings(refs, encoder, config.model, cache_dir=str(cache))
    assert {p: p.stat().st_mtime_ns for p in cache.iterdir()} == stamp  # reused as it was
    # The store is collected again: the same names, other (and longer) episodes.
    shutil.rmtree(store)
    write_synthetic_store(store, num_episodes=2, min_steps=30, max_steps=30, seed=5,
                          image_shape=IMAGES)
    refs = input_pipeline.list_episodes(store)
    training.compute_embeddings(refs, encoder, config.model, cache_dir=str(cache))
    for ref in refs:
        after = np.load(cache / f"{ref.key}.npy")
        assert after.shape[0] == ref.steps == 30 and before[ref.key].shape[0] == 20


def losses_of_a_short_run(store, devices):
    """Train losses of 3 steps, then the validation loss, on `devices` devices."""
    config = tiny_config(store)
    config.num_devices = devices
    task, state, put, splits = start(config)
    iterator = input_pipeline.train_iterator(config, splits.train)
    losses = []
    for _ in range(3):
        batch = put(next(iterator))
        assert len(batch["mask"].sharding.device_set) == devices
        state, metrics = training.train_step(state, batch, task)
        losses.append(float(metrics["loss"]))
    val = training.evaluate(state, task, input_pipeline.eval_batches(splits.val, batch_size=2),
                            put)
    return losses + [val["loss"]]


TWO_DEVICES = textwrap.dedent("""
    import json, os, sys
    os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=2"  # before jax loads
    sys.path[:0] = [{root!r}, {tests!r}]
    import jax
    from test_training import losses_of_a_short_run
    assert len(jax.devices()) == 2
    print(json.dumps(losses_of_a_short_run({store!r}, devices=2)))
""")


def test_two_devices_give_the_same_loss_as_one(store):
    code = TWO_DEVICES.format(root=str(ROOT), tests=str(ROOT / "tests"), store=str(store))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, env=_env())
    assert run.returncode == 0, run.stderr[-3000:]
    two = json.loads(run.stdout.strip().splitlines()[-1])
    one = losses_of_a_short_run(store, devices=1)  # here: one CPU device
    np.testing.assert_allclose(two, one, rtol=1e-5)
    assert one[0] != one[2]  # the steps did train


def _env():
    # Subprocesses check behaviour, not speed: XLA CPU compiles ~1/3 faster unoptimised.
    return dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS="--xla_backend_optimization_level=0")


def _train_py(*args):
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], capture_output=True,
                          text=True, timeout=300, cwd=ROOT, env=_env())


def test_train_py_autoencoder_then_dt_from_it(store, tmp_path):
    tiny = [f"--config.data.store={store}", "--config.model.image_shape=(24, 32, 3)",
            "--config.model.encoder_channels=(4, 8)", "--config.train.progress_bar=False",
            "--config.train.steps=1", "--config.train.max_eval_batches=1"]
    ae = tmp_path / "ae"
    run = _train_py("--config", "configs/autoencoder.py:runlocal", "--workdir", str(ae),
                    "--config.data.batch_size=4", *tiny)
    assert run.returncode == 0, run.stderr[-3000:]
    assert (ae / "best").is_dir() and (ae / metrics_lib.METRICS_FILE).exists()
    assert "memory allocator: tcmalloc" in run.stderr  # train.py restarted itself with it

    dt = tmp_path / "dt"
    dt_args = ["--config", "configs/full.py:runlocal", "--workdir", str(dt),
               f"--config.init_encoder_from={ae}", "--config.model.context_length=16",
               "--config.data.window=episode", "--config.data.batch_size=2", *tiny]
    run = _train_py(*dt_args)
    assert run.returncode == 0, run.stderr[-3000:]
    _, ae_variables = checkpoints.load_for_inference(ae, "best")
    config, dt_variables = checkpoints.load_for_inference(dt, "latest")
    assert config.init_encoder_from == str(ae)
    assert dt_variables["params"]["encoder"].keys() == ae_variables["params"]["encoder"].keys()

    # Bad input: one clear line, nonzero exit, the workdir untouched.
    before = {p: p.stat().st_mtime_ns for p in dt.rglob("*")}
    run = _train_py(*dt_args, "--config.optim.learning_rate=0.5")
    assert run.returncode != 0
    assert "train.py: error: workdir" in run.stderr and "optim.learning_rate" in run.stderr
    assert {p: p.stat().st_mtime_ns for p in dt.rglob("*")} == before


def test_init_from_grows_the_timestep_table_as_the_old_model_clipped(store, tmp_path):
    config = tiny_config(store)
    config.model.max_timestep = 20
    variables = training.init_variables(config, jax.random.PRNGKey(3))
    save_best_checkpoint(tmp_path / "short", variables, config)
    old = np.asarray(variables["params"]["timestep_embed"]["embedding"])

    longer = tiny_config(store)
    longer.model.max_timestep = 32  # e.g. a longer track's time limit than the checkpoint's
    longer.init_from = str(tmp_path / "short")
    grown, _ = training.initial_variables(longer, jax.random.PRNGKey(4))
    rows = np.asarray(grown["params"]["timestep_embed"]["embedding"])
    # Timesteps the old model saw keep their rows; later ones get its last row, which is what
    # the old model clipped them to, so the grown model acts as the loaded one did.
    assert rows.shape == (32, old.shape[1])
    np.testing.assert_array_equal(rows[:20], old)
    np.testing.assert_array_equal(rows[20:], np.repeat(old[-1:], 12, 0))
    for a, b in zip(jax.tree.leaves(grown["params"]["action_head"]),
                    jax.tree.leaves(variables["params"]["action_head"]), strict=True):
        np.testing.assert_array_equal(a, b)  # the rest is the checkpoint's

    shorter = tiny_config(store)
    shorter.model.max_timestep = 10  # a smaller table is not cut: the structures differ
    shorter.init_from = str(tmp_path / "short")
    with pytest.raises(checkpoints.CheckpointError):
        training.initial_variables(shorter, jax.random.PRNGKey(4))


def _started_from_a_saved_model(store, tmp_path, seed, **model):
    """(config, variables) of a saved tiny DT, and (config, variables) of a tiny DT with the
    `model` fields changed that starts from it (init_from)."""
    config = tiny_config(store)
    variables = training.init_variables(config, jax.random.PRNGKey(seed))
    save_best_checkpoint(tmp_path / "saved", variables, config)
    new = tiny_config(store)
    new.model.update(model)
    new.init_from = str(tmp_path / "saved")
    grown, _ = training.initial_variables(new, jax.random.PRNGKey(seed + 1))
    return config, variables, new, grown


def test_init_from_a_model_without_an_aim_head_starts_a_fresh_one(store, tmp_path):
    _, variables, _, grown = _started_from_a_saved_model(store, tmp_path, 3, aim_head=True)
    assert "aim_head" in grown["params"] and "aim_head" not in variables["params"]
    for a, b in zip(jax.tree.leaves(grown["params"]["action_head"]),
                    jax.tree.leaves(variables["params"]["action_head"]), strict=True):
        np.testing.assert_array_equal(a, b)  # the rest is the checkpoint's


def test_init_from_with_another_rtg_scale_embeds_every_return_as_before(store, tmp_path):
    config, variables, finer, grown = _started_from_a_saved_model(store, tmp_path, 7,
                                                                  rtg_scale=10.0)
    assert config.model.rtg_scale == 100.0
    kernel = np.asarray(variables["params"]["rtg_embed"]["kernel"])
    np.testing.assert_allclose(np.asarray(grown["params"]["rtg_embed"]["kernel"]), kernel * 0.1,
                               rtol=1e-6)
    # The same returns give the same outputs under either scale, and they do depend on them.
    batch = models.dummy_batch(config.model, 2, 3)
    batch["returns_to_go"] = jnp.asarray([[300.0, 280.0, 250.0], [120.0, 60.0, 0.0]])
    batch["timesteps"] = jnp.asarray([[0, 1, 2], [5, 6, 7]], jnp.int32)
    old = models.DecisionTransformer(config.model).apply(variables, batch, train=False)
    new = models.DecisionTransformer(finer.model).apply(grown, batch, train=False)
    for name in ("steer", "drift_logit"):
        np.testing.assert_allclose(np.asarray(new[name]), np.asarray(old[name]), rtol=1e-4,
                                   atol=1e-5)
    unscaled = models.DecisionTransformer(finer.model).apply(variables, batch, train=False)
    assert not np.allclose(np.asarray(unscaled["drift_logit"]), np.asarray(old["drift_logit"]),
                           atol=1e-5)


def test_init_from_an_rgb_model_starts_a_grayscale_one_that_sees_gray_frames_alike(store,
                                                                                   tmp_path):
    config, variables, gray, grown = _started_from_a_saved_model(store, tmp_path, 5,
                                                                 grayscale=True)
    assert grown["params"]["encoder"]["stem_conv"]["kernel"].shape[-2] == 1
    # On a frame whose channels are equal, the grayscale encoder's embedding is the RGB one's.
    rng = np.random.default_rng(0)
    level = rng.integers(0, 256, (2, *IMAGES[:2], 1), dtype=np.uint8)
    frames = jnp.asarray(np.repeat(level, 3, -1))
    rgb = models.encode_images(variables, frames, config=config.model)
    as_gray = models.encode_images(grown, frames, config=gray.model)
    np.testing.assert_allclose(np.asarray(as_gray), np.asarray(rgb), rtol=1e-4, atol=1e-4)


def test_init_from_a_world_frame_model_starts_a_kart_frame_one_with_fresh_state_features(
        store, tmp_path):
    _, variables, kart, grown = _started_from_a_saved_model(store, tmp_path, 9,
                                                            state_frame="kart")
    fresh = training.init_variables(kart, jax.random.PRNGKey(10))  # initial_variables' key
    for kind in ("params", "batch_stats"):
        for name in training.STATE_FEATURES:
            for a, b in zip(jax.tree.leaves(grown[kind][name]), jax.tree.leaves(fresh[kind][name]),
                            strict=True):
                np.testing.assert_array_equal(a, b)
    # Everything else is the checkpoint's (the world-frame features would see other inputs).
    for name in ("state_embed", "image_feature", "action_head", "block0"):
        for a, b in zip(jax.tree.leaves(grown["params"][name]),
                        jax.tree.leaves(variables["params"][name]), strict=True):
            np.testing.assert_array_equal(a, b)
    assert not np.array_equal(np.asarray(grown["params"]["velocity_feature"]["dense"]["kernel"]),
                              np.asarray(variables["params"]["velocity_feature"]["dense"]["kernel"]))
    # The same frame keeps them all.
    _, same, _, kept = _started_from_a_saved_model(store, tmp_path / "same", 9)
    for a, b in zip(jax.tree.leaves(kept), jax.tree.leaves(same), strict=True):
        np.testing.assert_array_equal(a, b)
    # An unknown frame is one clear error before anything runs.
    bad = tiny_config(store)
    bad.model.state_frame = "camera"
    with pytest.raises(training.ConfigError, match="model.state_frame must be one of"):
        training.validate_config(bad)


def test_only_outputs_trains_the_acceleration_column_alone_on_a_loaded_driftmodel(store,
                                                                                  tmp_path):
    # A DriftModel-like DT (steer and drift predicted, the acceleration input fixed at 1) is
    # the start of a FullModel that learns its throttle and nothing else.
    drift = tiny_config(store)
    drift.model.predict = ("steer", "drift")
    variables = training.init_variables(drift, jax.random.PRNGKey(11))
    save_best_checkpoint(tmp_path / "drift", variables, drift)
    full = tiny_config(store)
    full.model.predict = ("steer", "acceleration", "drift")
    full.model.hidden_action_inputs = ("acceleration",)  # the trunk sees what it saw: 1
    full.train.only_outputs = ("acceleration",)
    full.init_from = str(tmp_path / "drift")
    training.validate_config(full)
    task, state, put, splits = start(full)
    loaded = jax.device_get(state)
    batch = put(next(iter(input_pipeline.eval_batches(splits.train, batch_size=2))))
    losses = []
    for _ in range(6):
        state, step_metrics = training.train_step(state, batch, task)
        losses.append(float(step_metrics["loss_acceleration"]))
    trained = jax.device_get(state)
    # Exactly the acceleration column (kernel and bias) moved; every other parameter and the
    # BatchNorm statistics are bit for bit the DriftModel's.
    head, old = trained.params["action_head"], loaded.params["action_head"]
    assert not np.allclose(head["kernel"][:, 1], old["kernel"][:, 1])
    assert head["bias"][1] != old["bias"][1]
    for column in (0, 2, 3):
        np.testing.assert_array_equal(head["kernel"][:, column], old["kernel"][:, column])
        np.testing.assert_array_equal(head["bias"][column], old["bias"][column])
    rest = lambda tree: {k: v for k, v in tree.items() if k != "action_head"}  # noqa: E731
    for a, b in zip(jax.tree.leaves(rest(trained.params)), jax.tree.leaves(rest(loaded.params)),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(trained.batch_stats), jax.tree.leaves(loaded.batch_stats),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    assert losses[-1] < losses[0]  # the throttle does learn
    # Bad input: an output the model does not predict is one clear error before anything runs.
    bad = tiny_config(store)
    bad.train.only_outputs = ("brake",)
    with pytest.raises(training.ConfigError, match="train.only_outputs"):
        training.validate_config(bad)

