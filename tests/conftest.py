"""Shared fixtures. Module-specific fixtures live in their own test files."""

from __future__ import annotations

import os
from pathlib import Path

# One persistent XLA compilation cache for the tests and every process they start (train.py,
# evaluation and collection workers inherit the environment): a program compiled once is not
# compiled again by the next fresh process. Set before anything imports JAX.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path.home() / ".cache" / "jaxkart" / "jax_compilation_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jaxkart import episode_store, models  # noqa: E402


def tiny_config(**overrides):
    """A model small enough to compile and train in seconds on 2 CPU cores."""
    cfg = models.default_model_config()
    cfg.image_shape = (32, 32, 3)
    cfg.encoder_channels = (4, 8, 8, 16)
    cfg.stem_channels = 4
    cfg.image_embed_dim = 16
    cfg.feature_dim = 16
    cfg.embed_dim = 16
    cfg.n_layers = 2
    cfg.n_heads = 2
    cfg.mlp_dim = 32
    cfg.max_timestep = 64
    cfg.context_length = 12
    cfg.rtg_scale = 10.0
    cfg.update(overrides)
    return cfg


def random_batch(cfg, b, t, seed=0):
    """A random DT batch [b, t] of the real dtypes, every step real."""
    rng = np.random.default_rng(seed)
    batch = {
        "images": rng.integers(0, 256, (b, t, *cfg.image_shape), dtype=np.uint8),
        "velocity": rng.normal(0, 10, (b, t, 3)).astype(np.float32),
        "rotation": rng.normal(0, 1, (b, t, 4)).astype(np.float32),
        "actions": np.concatenate([rng.uniform(-1, 1, (b, t, 2)),
                                   rng.integers(0, 2, (b, t, 2))], -1).astype(np.float32),
        "returns_to_go": rng.normal(50, 20, (b, t)).astype(np.float32),
        "timesteps": np.tile(np.arange(t, dtype=np.int32), (b, 1)),
        "mask": np.ones((b, t), bool),
    }
    if cfg.frozen_encoder:
        batch["image_embeddings"] = rng.normal(0, 1, (b, t, cfg.image_embed_dim)).astype(
            np.float32)
        del batch["images"]
    return batch


TINY_IMAGES = (24, 32, 3)  # the frames of the tiny training tests


def save_best_checkpoint(workdir, variables, config):
    """Writes `variables` as the best checkpoint (step 1) of a training workdir: a model to
    start from (init_from) or to evaluate."""
    from jaxkart import checkpoints

    saved = checkpoints.Checkpoints(workdir)
    saved.save_best(1, variables, config, 0.5)
    saved.wait()
    saved.close()
    return workdir


def tiny_dt_config(store, **train):
    """The shared tiny DT training config on TINY_IMAGES frames: whole episodes padded to 16
    steps, batch 2 (the tests that use it share their compiled steps)."""
    from configs import default

    config = default.get_config()
    config.data.store = str(store)
    config.data.window = "episode"
    config.data.batch_size = 2
    config.model.image_shape = TINY_IMAGES
    config.model.encoder_channels = (4, 8)
    config.model.context_length = 16
    config.optim.learning_rate = 3e-3
    config.optim.warmup_steps = 5
    config.train.progress_bar = False
    config.train.update(train)
    return config


def write_collect_config(path, store, schedule, *, max_steps, render=True, workers=2,
                         base_seed=0):
    """A collection config file for a test (ml_collections config flags can't set lists)."""
    path.write_text(
        "from configs import collect_small\n"
        "def get_config():\n"
        "    c = collect_small.get_config()\n"
        f"    c.store = {str(store)!r}\n"
        f"    c.max_steps = {max_steps}\n"
        f"    c.render = {render}\n"
        f"    c.workers = {workers}\n"
        f"    c.base_seed = {base_seed}\n"
        f"    c.schedule = {schedule}\n"
        "    return c\n")
    return path


def write_synthetic_store(store_dir, num_episodes=6, min_steps=20, max_steps=40,
                          image_shape=(96, 128, 3), seed=0):
    """Writes `num_episodes` small random episodes in the real store format; returns the path.

    Rewards are -1 per step plus random progress, so returns-to-go look like the game's. Aim
    points are a function of the image (`synthetic_aim_points`), so a planner can learn them.
    """
    rng = np.random.default_rng(seed)
    for i in range(num_episodes):
        steps = int(rng.integers(min_steps, max_steps + 1))
        actions = np.stack([
            rng.uniform(-1, 1, steps),            # steer
            rng.uniform(0, 1, steps),             # acceleration
            rng.integers(0, 2, steps),            # drift
            rng.integers(0, 2, steps),            # brake
        ], axis=1).astype(np.float32)
        rewards = (-1.0 + rng.uniform(0, 2.5, steps)).astype(np.float32)
        images = rng.integers(0, 256, (steps, *image_shape), dtype=np.uint8)
        arrays = dict(
            images=images,
            velocity=rng.normal(0, 10, (steps, 3)).astype(np.float32),
            rotation=rng.normal(0, 1, (steps, 4)).astype(np.float32),
            actions=actions,
            rewards=rewards,
            aim_points=synthetic_aim_points(images),
        )
        meta = dict(controller="synthetic", drift=True, noise_level=0.0, seed=i,
                    track="synthetic", laps=1, finished=True, rescues=0,
                    **{"return": float(rewards.astype(np.float64).sum())})
        episode_store.write_episode(store_dir, episode_store.episode_name(i), arrays, meta)
    return store_dir


def synthetic_aim_points(images):
    """float32 [T, 2] in (-1, 1) from uint8 images [T, H, W, 3]: x from the right half's
    brightness minus the left half's (so a mirrored frame has -x), y from the top's minus the
    bottom's, each scaled by its spread over the episode. Draws no random numbers."""
    x = images.astype(np.float64).mean(axis=-1)
    half_h, half_w = x.shape[1] // 2, x.shape[2] // 2
    dx = x[:, :, half_w:].mean(axis=(1, 2)) - x[:, :, :half_w].mean(axis=(1, 2))
    dy = x[:, :half_h].mean(axis=(1, 2)) - x[:, half_h:].mean(axis=(1, 2))
    return np.tanh(np.stack([dx / (dx.std() + 1e-6), dy / (dy.std() + 1e-6)], -1)
                   ).astype(np.float32)


@pytest.fixture
def synthetic_store(tmp_path):
    """A store of 6 random episodes (20-40 steps, 96x128x3 images) in tmp_path/store."""
    return write_synthetic_store(tmp_path / "store")


@pytest.fixture(scope="session")
def dt_workdir(tmp_path_factory):
    """A tiny DT trained for one step on synthetic 96x128 episodes (best and latest)."""
    from configs import default
    from jaxkart import training

    base = tmp_path_factory.mktemp("dt")
    store = write_synthetic_store(base / "store", num_episodes=3, min_steps=10, max_steps=16,
                                  seed=2)
    config = default.get_config()
    config.data.store = str(store)
    config.data.window = "episode"
    config.data.batch_size = 2
    config.model.context_length = 16
    config.train.update(steps=1, eval_every=1, checkpoint_every=1, progress_bar=False,
                        max_eval_batches=1)
    training.train_and_evaluate(config, base / "dt")
    return base / "dt"


@pytest.fixture(scope="module")
def module_jax_cache(tmp_path_factory):
    """A persistent XLA compilation cache of one test module's own (its subprocesses share it)."""
    return tmp_path_factory.mktemp("jax_cache")
