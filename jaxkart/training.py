"""Training: train state, the jitted train/validation steps, and the loop.

One loop trains every task of config.task ("dt", "autoencoder", "planner"): the task's entry in
`jaxkart.tasks` gives its model, examples, loss and variables.

`train_step(state, batch, task)` and `eval_step(state, batch, task)` are module-level pure
functions, jitted once per `Task` (a static bundle of model, optimizer and loss settings,
compared by the config it came from). Batches are split over a 1-D device mesh on their
leading axis; the state is replicated. Per-step randomness is `fold_in(state.rng, state.step)`,
so a resumed run draws the same dropout masks as an uninterrupted one.

Several processes (`jaxkart.distributed`, started by train.py's flags) train as one: the mesh
holds every process's devices, each reads its own rows of each global batch, all take every
step and call every Orbax save; process 0 alone writes the run's other files.

`train_and_evaluate` first completes the config it is given (`checkpoints.upgrade_config`), so
everything after reads its fields directly.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxkart import checkpoints, distributed, fileio, input_pipeline, models, tasks
from jaxkart import metrics as metrics_lib

ACTION_NAMES = models.ACTION_NAMES
TASKS = tuple(tasks.TASKS)  # the config.task values


class ConfigError(ValueError):
    """A config that cannot be trained as given (a clear, one-line reason)."""


class NonFiniteError(RuntimeError):
    """The loss (or the model) stopped being finite; training stopped before saving it."""


# Errors that mean "bad input", reported by train.py as one line with a nonzero exit.
USER_ERRORS = (ConfigError, input_pipeline.DataError, checkpoints.CheckpointError,
               NonFiniteError)


class TrainState(NamedTuple):
    """Everything a step changes: a small immutable pytree (what a checkpoint holds)."""

    step: jax.Array  # int32 [], optimizer steps taken
    params: Any  # the model's trainable parameters
    batch_stats: Any  # BatchNorm running statistics
    opt_state: Any  # optax state (AdamW moments, clipping has none)
    rng: jax.Array  # uint32 [2], base key; step t uses fold_in(rng, t)


@dataclasses.dataclass(frozen=True)
class Task:
    """Static settings of the jitted steps (built by `make_task`).

    Compared and hashed by `key` alone (the config fields and devices it was built from), so
    runs of the same config in one process share the compiled steps.
    """

    key: str  # what the rest is built from; the only field compared
    name: str  # config.task: the jaxkart.tasks entry the model, inputs and loss come from
    model: nn.Module  # DecisionTransformer, AutoEncoder or Planner
    model_inputs: Callable[[Mapping[str, jax.Array]], Any]  # batch -> what the model takes
    loss_sums: tasks.LossSums  # (outputs, batch) -> ({name: masked sum}, mask count)
    optimizer: optax.GradientTransformation
    learning_rate: Callable[[jax.Array], jax.Array]  # the schedule (for logging)
    loss_weights: tuple[tuple[str, float], ...]  # (name, weight) of each loss term
    replicated: NamedSharding | None = None  # sharding of the state
    batch_sharding: NamedSharding | None = None  # sharding of batches (leading axis)
    # train.only_outputs: the action head's columns that train (every other parameter and the
    # BatchNorm statistics stay as loaded); () trains everything
    only_columns: tuple[int, ...] = ()

    def __eq__(self, other):
        return isinstance(other, Task) and self.key == other.key

    def __hash__(self):
        return hash(self.key)


# ----------------------------------------------------------------------------------------------
# Optimizer.

def learning_rate_schedule(optim: ml_collections.ConfigDict, total_steps: int) -> optax.Schedule:
    """Linear warmup from 0 to optim.learning_rate, then constant or cosine decay to the end."""
    peak, warmup = optim.learning_rate, max(int(optim.warmup_steps), 0)
    if optim.schedule == "constant":
        if warmup == 0:
            return optax.constant_schedule(peak)
        return optax.join_schedules(
            [optax.linear_schedule(0.0, peak, warmup), optax.constant_schedule(peak)], [warmup])
    if optim.schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(
            0.0, peak, warmup, max(total_steps, warmup + 1),
            end_value=peak * optim.end_learning_rate_fraction)
    raise ConfigError(f"optim.schedule must be constant or cosine, not {optim.schedule!r}")


def weight_decay_mask(params: Any) -> Any:
    """True for the leaves that decay: Dense/Conv kernels; biases, norm scales and embedding
    tables (`embedding`) do not."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: getattr(path[-1], "key", None) == "kernel", params)


HEAD = "action_head"  # the DT's Dense of the four action outputs (models.ACTION_NAMES' order)


def head_columns_mask(tree: Any, columns: tuple[int, ...]) -> Any:
    """1 for the action head's `columns` (its kernel's and bias's last axis), 0 everywhere else,
    shaped as `tree` (params, or updates of them)."""
    def one(path, leaf):
        if getattr(path[0], "key", None) != HEAD:
            return jnp.zeros_like(leaf)
        keep = jnp.zeros(leaf.shape[-1], leaf.dtype).at[jnp.array(columns)].set(1)
        return jnp.broadcast_to(keep, leaf.shape)
    return jax.tree_util.tree_map_with_path(one, tree)


def make_optimizer(optim: ml_collections.ConfigDict, total_steps: int,
                   only_columns: tuple[int, ...] = ()
                   ) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Gradient clipping by global norm, then AdamW with the schedule inside Adam's update; with
    only_columns, every update outside those action-head columns is zeroed last (weight decay
    included), so the rest of the network stays exactly as it was."""
    schedule = learning_rate_schedule(optim, total_steps)
    parts = []
    if optim.grad_clip_norm > 0:
        parts.append(optax.clip_by_global_norm(optim.grad_clip_norm))
    parts.append(optax.adamw(schedule, b1=optim.b1, b2=optim.b2, eps=optim.eps,
                             weight_decay=optim.weight_decay, mask=weight_decay_mask))
    if only_columns:
        parts.append(optax.stateless(lambda updates, params=None: jax.tree.map(
            jnp.multiply, updates, head_columns_mask(updates, only_columns))))
    return optax.chain(*parts), schedule


# ----------------------------------------------------------------------------------------------
# Losses: each task's lives with it (jaxkart.tasks), as masked sums and the mask count, so
# validation can add them up over many batches exactly; a step's loss is sum / count.

dt_loss_sums = tasks.dt_loss_sums
autoencoder_loss_sums = tasks.autoencoder_loss_sums
planner_loss_sums = tasks.planner_loss_sums


def _total(task: Task, sums: Mapping[str, jax.Array], count: jax.Array):
    """(weighted total loss, {loss_<name>: mean}) from masked sums."""
    denominator = jnp.maximum(count, 1.0)
    means = {f"loss_{name}": sums[name] / denominator for name in sums}
    total = sum(weight * means[f"loss_{name}"] for name, weight in task.loss_weights)
    return total, means


# ----------------------------------------------------------------------------------------------
# The steps.

@functools.partial(jax.jit, static_argnames="task", donate_argnames="state")
def train_step(state: TrainState, batch: Mapping[str, jax.Array],
               task: Task) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimizer step on `batch`; returns the new state and scalar metrics
    (loss, loss_<action>, grad_norm, learning_rate)."""
    if task.batch_sharding is not None:
        batch = jax.lax.with_sharding_constraint(batch, task.batch_sharding)
    dropout_rng = jax.random.fold_in(state.rng, state.step)

    def loss_fn(params):
        outputs, updates = task.model.apply(
            {"params": params, "batch_stats": state.batch_stats}, task.model_inputs(batch),
            train=True, rngs={"dropout": dropout_rng}, mutable=["batch_stats"])
        sums, count = task.loss_sums(outputs, batch)
        loss, means = _total(task, sums, count)
        return loss, (means, updates["batch_stats"])

    if task.only_columns:  # differentiate by the head alone: the backward pass is one Dense
        params = state.params

        def head_loss(head):
            return loss_fn({**params, HEAD: head})

        (loss, (means, _)), head_grads = jax.value_and_grad(head_loss, has_aux=True)(params[HEAD])
        grads = {**jax.tree.map(jnp.zeros_like, params), HEAD: head_grads}
        grads = jax.tree.map(jnp.multiply, grads, head_columns_mask(grads, task.only_columns))
        batch_stats = state.batch_stats  # the frozen network's statistics stay as loaded
    else:
        (loss, (means, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params)
    updates, opt_state = task.optimizer.update(grads, state.opt_state, state.params)
    new_state = TrainState(step=state.step + 1, params=optax.apply_updates(state.params, updates),
                           batch_stats=batch_stats, opt_state=opt_state, rng=state.rng)
    if task.replicated is not None:
        new_state = jax.lax.with_sharding_constraint(new_state, task.replicated)
    metrics = {"loss": loss, **means, "grad_norm": optax.tree.norm(grads),
               "learning_rate": task.learning_rate(state.step)}
    return new_state, metrics


@functools.partial(jax.jit, static_argnames="task")
def eval_step(state: TrainState, batch: Mapping[str, jax.Array],
              task: Task) -> dict[str, jax.Array]:
    """Validation on `batch` (eval-mode BatchNorm, no dropout): masked loss sums and `count`."""
    if task.batch_sharding is not None:
        batch = jax.lax.with_sharding_constraint(batch, task.batch_sharding)
    outputs = task.model.apply({"params": state.params, "batch_stats": state.batch_stats},
                               task.model_inputs(batch), train=False)
    sums, count = task.loss_sums(outputs, batch)
    return {**sums, "count": count}


@jax.jit
def all_finite(tree: Any) -> jax.Array:
    """True where every floating-point leaf of `tree` is finite (one reduction on the device)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def summarize_eval(task: Task, totals: Mapping[str, float]) -> dict[str, float]:
    """Added-up eval_step sums -> {loss, loss_<name>} means over every validation step."""
    count = max(float(totals["count"]), 1.0)
    means = {f"loss_{name}": float(totals[name]) / count for name, _ in task.loss_weights}
    means["loss"] = sum(weight * means[f"loss_{name}"] for name, weight in task.loss_weights)
    return means


def evaluate(state: TrainState, task: Task, batches: Iterable[Mapping[str, np.ndarray]],
             put: Callable = lambda b: b) -> dict[str, float]:
    """The validation losses over all `batches` (each step weighs the same)."""
    totals = None
    for batch in batches:
        sums = eval_step(state, put(batch), task)
        totals = sums if totals is None else jax.tree.map(jnp.add, totals, sums)
    if totals is None:
        raise input_pipeline.DataError("the validation split gave no batches")
    return summarize_eval(task, jax.device_get(totals))


# ----------------------------------------------------------------------------------------------
# Building a run: devices, task, state.

def make_mesh(num_devices: int = 0) -> Mesh:
    """A 1-D ("data",) mesh over the first `num_devices` local devices (0: all); with several
    processes, over those of every process, process by process (so process p's devices hold
    the p-th block of rows of a batch)."""
    devices = jax.local_devices()
    if num_devices < 0 or num_devices > len(devices):
        raise ConfigError(f"num_devices={num_devices} but {len(devices)} local devices exist")
    if jax.process_count() == 1:
        return Mesh(np.array(devices[:num_devices or len(devices)]), ("data",))
    by_process = [[d for d in jax.devices() if d.process_index == p]
                  for p in range(jax.process_count())]
    per_process = num_devices or min(len(d) for d in by_process)
    if any(len(d) < per_process for d in by_process):
        raise ConfigError(f"num_devices={num_devices} but a process has only "
                          f"{min(len(d) for d in by_process)} devices")
    return Mesh(np.array([d for local in by_process for d in local[:per_process]]), ("data",))


def batch_putter(mesh: Mesh) -> Callable[[Mapping[str, np.ndarray]], dict[str, jax.Array]]:
    """host batch -> global arrays split over the mesh on the leading (batch) axis.

    With several processes each passes its own rows (its shard, `input_pipeline.train_dataset`);
    the global batch is theirs stacked in process order."""
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    if jax.process_count() == 1:
        return lambda batch: jax.device_put(dict(batch), sharding)
    return lambda batch: {key: jax.make_array_from_process_local_data(sharding, value)
                          for key, value in batch.items()}


def make_task(config: ml_collections.ConfigDict, mesh: Mesh | None = None) -> Task:
    """The static part of the steps for config.task (its `jaxkart.tasks` entry)."""
    task = tasks.get(config.task)
    only_columns = tuple(ACTION_NAMES.index(name) for name in config.train.only_outputs)
    tx, schedule = make_optimizer(config.optim, config.train.steps, only_columns)
    weights = task.loss_weights(config)
    replicated = batch_sharding = None
    if mesh is not None:
        replicated = NamedSharding(mesh, PartitionSpec())
        batch_sharding = NamedSharding(mesh, PartitionSpec("data"))
    key = json.dumps({
        "task": config.task, "model": checkpoints.config_to_dict(config.model),
        "optim": checkpoints.config_to_dict(config.optim),
        "steps": config.train.steps if config.optim.schedule == "cosine" else None,
        "loss_weights": weights, "loss": checkpoints.config_to_dict(config.loss),
        "only_outputs": list(config.train.only_outputs),
        "devices": None if mesh is None else [d.id for d in mesh.devices.flat]}, sort_keys=True)
    return Task(key=key, name=task.name,
                model=task.model(ml_collections.FrozenConfigDict(config.model)),
                model_inputs=task.model_inputs, loss_sums=task.loss_sums(config), optimizer=tx,
                learning_rate=schedule, loss_weights=weights, replicated=replicated,
                batch_sharding=batch_sharding, only_columns=only_columns)


def init_variables(config: ml_collections.ConfigDict, rng: jax.Array) -> dict:
    """Freshly initialised {"params", "batch_stats"} of config.task's model."""
    return tasks.get(config.task).init_variables(config.model, rng)


def _fresh_encoder(model_config, rng: jax.Array) -> dict:
    """A randomly initialised encoder's {"params", "batch_stats"} (an AutoEncoder's half)."""
    return _encoder_variables(models.init_autoencoder_variables(model_config, rng), "init")


def _encoder_variables(variables: Mapping, source: str) -> dict:
    params, batch_stats = variables.get("params", {}), variables.get("batch_stats", {})
    if "encoder" not in params:
        raise checkpoints.CheckpointError(f"the best checkpoint of {source} has no encoder")
    return {"params": params["encoder"], "batch_stats": batch_stats.get("encoder", {})}


def _without_encoder(variables: Mapping) -> dict:
    return {k: {n: v for n, v in tree.items() if n != "encoder"} for k, tree in variables.items()}


def _fit_loaded(loaded: dict, model_config, source: str, source_model=None) -> dict:
    """`loaded` (a checkpoint's variables, of a model configured as `source_model`) adapted to
    `model_config` where that keeps its behaviour, before any structure check or the frozen
    encoder's split:
    - a larger model.max_timestep: the timestep table grown, its last row repeated (the loaded
      model clipped timesteps there, so the grown one acts as it did at every timestep);
    - model.grayscale from an RGB checkpoint: the encoder's stem kernel summed over its 3 colour
      channels (on a gray frame, R = G = B, it computes exactly what the RGB encoder did);
    - another model.rtg_scale: the return embedding's kernel times new/old scale, so every
      return embeds as before (a finer scale then lets training move the return's weight
      faster: Adam's step is the same size, the input it multiplies larger).
    Anything else is left for require_same_structure to report."""
    params = dict(loaded.get("params", {}))
    old_scale = None if source_model is None else float(source_model.rtg_scale)
    kernel = params.get("rtg_embed", {}).get("kernel")
    if kernel is not None and old_scale and old_scale != float(model_config.rtg_scale):
        ratio = float(model_config.rtg_scale) / old_scale
        logging.info("init_from=%s: rtg_scale %g -> %g, the return embedding's kernel times %g",
                     source, old_scale, float(model_config.rtg_scale), ratio)
        params["rtg_embed"] = {**params["rtg_embed"], "kernel": jnp.asarray(kernel) * ratio}
    table = params.get("timestep_embed", {}).get("embedding")
    rows = int(model_config.max_timestep)
    if table is not None and table.shape[0] < rows:
        logging.info("init_from=%s: timestep table grown from %d to %d rows (the last row "
                     "repeated)", source, table.shape[0], rows)
        table = jnp.asarray(table)
        grown = jnp.concatenate([table, jnp.repeat(table[-1:], rows - table.shape[0], 0)])
        params["timestep_embed"] = {**params["timestep_embed"], "embedding": grown}
    stem = params.get("encoder", {}).get("stem_conv", {}).get("kernel")
    if model_config.grayscale and stem is not None and stem.shape[-2] == 3:
        logging.info("init_from=%s: the RGB stem kernel summed over colours for a grayscale "
                     "model", source)
        encoder = params["encoder"]
        params["encoder"] = {**encoder, "stem_conv": {
            **encoder["stem_conv"], "kernel": jnp.sum(jnp.asarray(stem), -2, keepdims=True)}}
    return {**loaded, "params": params}


STATE_FEATURES = ("velocity_feature", "rotation_feature")


def _fresh_state_features(loaded: dict, fresh: dict, model_config, source_config,
                          source: str) -> dict:
    """`loaded` with the velocity and rotation features (params and BatchNorm stats) of `fresh`
    where init_from's model.state_frame is not `model_config`'s: they were fit to other inputs
    (world- vs kart-frame), so they start over; the rest of the model is kept."""
    source_model = (source_config or {}).get("model") or {}
    old = source_model.get("state_frame", "world")
    if old == model_config.state_frame or "velocity_feature" not in loaded.get("params", {}):
        return loaded
    logging.info("init_from=%s: model.state_frame %s -> %s, the velocity and rotation "
                 "features start fresh", source, old, model_config.state_frame)
    return {k: {**tree, **{n: fresh[k][n] for n in STATE_FEATURES if n in fresh.get(k, {})}}
            for k, tree in loaded.items()}


def initial_variables(config: ml_collections.ConfigDict, rng: jax.Array,
                      load_init: bool = True) -> tuple[dict, dict | None]:
    """(trained variables, frozen encoder variables or None) at step 0.

    Fresh, then overwritten by config.init_from (all variables of a best checkpoint of the same
    task) and config.init_encoder_from (the encoder of an AE's, DT's or planner's best
    checkpoint). With
    model.frozen_encoder the encoder is not trained and is returned apart. load_init=False
    skips both (the structure is the same).
    """
    variables = init_variables(config, rng)
    frozen = tasks.get(config.task).frozen_encoder(config)
    encoder = None
    if config.init_from and load_init:
        source_config, loaded = checkpoints.load_for_inference(config.init_from, "best")
        loaded = {k: loaded.get(k, {}) for k in ("params", "batch_stats")}
        loaded = _fit_loaded(loaded, config.model, config.init_from,
                             source_config.get("model"))
        if frozen and "encoder" in loaded["params"]:
            encoder = _encoder_variables(loaded, config.init_from)
            loaded = _without_encoder(loaded)
        if "aim_head" in variables["params"] and "aim_head" not in loaded["params"]:
            logging.info("init_from=%s has no aim head: model.aim_head starts fresh",
                         config.init_from)
            loaded = {**loaded, "params": {**loaded["params"],
                                           "aim_head": variables["params"]["aim_head"]}}
        checkpoints.require_same_structure(
            variables, loaded, f"the best checkpoint of init_from={config.init_from}")
        loaded = _fresh_state_features(loaded, variables, config.model, source_config,
                                       config.init_from)
        variables = loaded
    if config.init_encoder_from and load_init:
        _, loaded = checkpoints.load_for_inference(config.init_encoder_from, "best")
        loaded_encoder = _encoder_variables(loaded, config.init_encoder_from)
        expected = (_encoder_variables(variables, "the model") if not frozen else
                    jax.eval_shape(functools.partial(_fresh_encoder, config.model), rng))
        checkpoints.require_same_structure(
            expected, loaded_encoder,
            f"the encoder of init_encoder_from={config.init_encoder_from}")
        if frozen:
            encoder = loaded_encoder
        else:
            variables = {k: {**variables[k], "encoder": loaded_encoder[k]}
                         for k in ("params", "batch_stats")}
    if frozen and encoder is None:
        if load_init:
            logging.warning("frozen encoder without init_encoder_from: using a random encoder")
        encoder = _fresh_encoder(config.model, rng)
    return variables, encoder


def create_train_state(config: ml_collections.ConfigDict, task: Task,
                       load_init: bool = True) -> tuple[TrainState, dict | None]:
    """(state at step 0, frozen encoder variables or None); see `initial_variables`."""
    params_rng, dropout_rng = jax.random.split(jax.random.PRNGKey(config.seed))
    variables, encoder = initial_variables(config, params_rng, load_init)
    params = variables["params"]
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params,
                       batch_stats=variables.get("batch_stats", {}),
                       opt_state=task.optimizer.init(params), rng=dropout_rng)
    return state, encoder


def inference_variables(state: TrainState, encoder: Mapping | None) -> dict:
    """The variables a policy applies: the state's, with the frozen encoder put back in."""
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    if encoder is not None:
        variables = {"params": {**state.params, "encoder": encoder["params"]},
                     "batch_stats": {**state.batch_stats, "encoder": encoder["batch_stats"]}}
    return variables


# ----------------------------------------------------------------------------------------------
# Frozen encoder: embeddings of every frame, computed once.

def _fingerprint(tree: Any) -> str:
    digest = hashlib.sha1()
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        digest.update(np.ascontiguousarray(leaf).tobytes())
    return digest.hexdigest()


def compute_embeddings(episodes: Iterable[input_pipeline.EpisodeRef], encoder: Mapping,
                       model_config, chunk: int = 256, cache_dir: str | None = None,
                       progress: bool = False) -> dict[str, np.ndarray] | str:
    """Eval-mode encoder embeddings float32 [T, D] of every frame of `episodes`.

    Returns {EpisodeRef.key: array}, or with cache_dir the directory of `<key>.npy` files,
    reused when they were made by the same encoder from the same episode: `<key>.meta` holds
    the sha1 of the episode's meta.json (seed, steps, settings, return), so an episode
    collected again under the same name is encoded again.
    """
    from jaxkart import episode_store

    encode = jax.jit(functools.partial(models.encode_images, config=model_config))
    variables = {"params": {"encoder": encoder["params"]},
                 "batch_stats": {"encoder": encoder["batch_stats"]}}
    fingerprint = _fingerprint(encoder)
    if cache_dir is not None:
        cache = Path(cache_dir)
        cache.mkdir(parents=True, exist_ok=True)
        info_file = cache / "encoder.json"
        info = json.loads(info_file.read_text()) if info_file.exists() else {}
        if info.get("fingerprint") != fingerprint:
            for old in [*cache.glob("*.npy"), *cache.glob("*.meta")]:
                old.unlink()
            info_file.write_text(json.dumps({"fingerprint": fingerprint}))
    table = {}
    episodes = list(episodes)
    for ref in _progress(episodes, progress, "embedding frames"):
        if cache_dir is not None:
            source = hashlib.sha1((ref.path / "meta.json").read_bytes()).hexdigest()
            if _cached(Path(cache_dir), ref, source):
                continue
        images = episode_store.Episode.open(ref.path).images
        out = np.empty((len(images), model_config.image_embed_dim), np.float32)
        for start in range(0, len(images), chunk):
            frames = np.asarray(images[start:start + chunk])
            padded = np.zeros((chunk, *frames.shape[1:]), np.uint8)
            padded[:len(frames)] = frames  # one shape: compiles once
            out[start:start + len(frames)] = np.asarray(encode(variables, padded))[:len(frames)]
        if cache_dir is None:
            table[ref.key] = out
        else:
            fileio.save_npy(Path(cache_dir) / f"{ref.key}.npy", out)
            fileio.write_text(Path(cache_dir) / f"{ref.key}.meta", source)
    return table if cache_dir is None else str(cache_dir)


def _cached(cache: Path, ref: input_pipeline.EpisodeRef, source: str) -> bool:
    """Whether the cache holds `ref`'s embeddings, made from the episode it is now."""
    array, meta = cache / f"{ref.key}.npy", cache / f"{ref.key}.meta"
    if not (array.exists() and meta.exists()) or meta.read_text().strip() != source:
        return False
    return np.load(array, mmap_mode="r", allow_pickle=False).shape[0] == ref.steps


def _progress(items, enabled: bool, desc: str):
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, leave=False)


# ----------------------------------------------------------------------------------------------
# Config checks.

def validate_config(config: ml_collections.ConfigDict) -> None:
    """Raises ConfigError on a config that cannot run (before anything is written)."""
    if config.task not in tasks.TASKS:
        raise ConfigError(f"task must be one of {TASKS}, not {config.task!r}")
    task = tasks.get(config.task)
    if config.model.state_frame not in models.STATE_FRAMES:
        raise ConfigError(f"model.state_frame must be one of {models.STATE_FRAMES}, not "
                          f"{config.model.state_frame!r}")
    shape = config.model.image_shape
    if (not isinstance(shape, tuple | list) or len(shape) != 3 or shape[-1] != 3
            or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in shape)):
        raise ConfigError(f"model.image_shape must be (height, width, 3) as the store's frames, "
                          f"e.g. \"(96, 128, 3)\", not {shape!r}")
    predict = tuple(config.model.predict)
    unknown = [p for p in predict if p not in ACTION_NAMES]
    if unknown or not predict:
        raise ConfigError(f"model.predict must be a non-empty subset of {ACTION_NAMES}, "
                          f"not {predict}")
    for name in predict:
        if name not in config.loss.weights:
            raise ConfigError(f"loss.weights has no weight for predicted action {name!r}")
    threshold = config.model.acceleration_threshold
    if not 0.0 <= threshold < 1.0 or (threshold and "acceleration" not in predict):
        raise ConfigError(f"model.acceleration_threshold must be in [0, 1) and needs "
                          f"'acceleration' in model.predict, not {threshold} with {predict}")
    only = tuple(config.train.only_outputs)
    if only and (task.name != "dt" or any(name not in predict for name in only)):
        raise ConfigError(f"train.only_outputs must name predicted actions of a DT or BC "
                          f"(model.predict {predict}), e.g. \"('acceleration',)\", not {only!r}")
    hidden = config.model.hidden_action_inputs
    if any(name not in ACTION_NAMES for name in hidden):
        raise ConfigError(f"model.hidden_action_inputs must be a tuple of names from "
                          f"{ACTION_NAMES}, e.g. \"('drift',)\", not {hidden!r}")
    if config.model.frozen_encoder and not task.can_freeze_encoder:
        raise ConfigError(f"the {task.name} trains the encoder: model.frozen_encoder must be "
                          f"False")
    if (config.init_from or config.init_encoder_from) and not task.takes_init:
        takers = " or ".join(t.name for t in tasks.TASKS.values() if t.takes_init)
        raise ConfigError(f"init_from / init_encoder_from apply to task={takers} only")
    if config.init_from and config.init_encoder_from:
        raise ConfigError("set init_from (all variables) or init_encoder_from, not both")
    if not config.embedding_cache:
        raise ConfigError("embedding_cache must be memory, disk or a directory, not empty")
    for field in ("steps", "log_every", "eval_every", "checkpoint_every", "keep_checkpoints"):
        if int(config.train[field]) <= 0:
            raise ConfigError(f"train.{field} must be positive, not {config.train[field]}")
    if config.data.batch_size <= 0:
        raise ConfigError(f"data.batch_size must be positive, not {config.data.batch_size}")
    devices = len(jax.local_devices()) if config.num_devices == 0 else config.num_devices
    devices *= jax.process_count()  # the mesh holds as many of every process's devices
    if config.data.batch_size % devices:
        raise ConfigError(f"data.batch_size={config.data.batch_size} does not split over "
                          f"{devices} devices: set --config.num_devices to a divisor")


# ----------------------------------------------------------------------------------------------
# The loop.

def _fetch_mean(history: list[dict]) -> dict[str, float]:
    stacked = jax.device_get(history)
    return {k: float(np.mean([h[k] for h in stacked])) for k in stacked[0]}


class _FiniteGuard:
    """Checks the loss and gradient norm of every step (in batches, at the loop's sync points)
    and the model before it is saved: a non-finite value stops the run, naming the step, before
    any checkpoint of it is written."""

    def __init__(self, workdir: Path, saved_step: int | None):
        self.workdir, self.saved_step, self.unchecked = workdir, saved_step, []
        self.kept = checkpoints.has_any_checkpoint(workdir)  # then a new config is refused

    def add(self, step: int, metrics: Mapping[str, jax.Array]) -> None:
        self.unchecked.append((step, metrics["loss"], metrics["grad_norm"]))

    def check_steps(self) -> None:
        values = jax.device_get([(loss, norm) for _, loss, norm in self.unchecked])
        for (step, _, _), (loss, norm) in zip(self.unchecked, values, strict=True):
            if not (math.isfinite(float(loss)) and math.isfinite(float(norm))):
                self.fail(f"the training loss is {float(loss)} (gradient norm {float(norm)}) "
                          f"at step {step}")
        self.unchecked = []

    def check_model(self, step: int, variables: Any) -> None:
        if not bool(all_finite(variables)):
            self.fail(f"the model's parameters are not finite after step {step}")

    def check_val(self, step: int, loss: float) -> None:
        if not math.isfinite(loss):
            self.fail(f"the validation loss is {loss} at step {step}")

    def saved(self, step: int | None = None) -> None:
        """A checkpoint was saved (a full one of `step`, or with None the best one)."""
        self.kept = True
        if step is not None:
            self.saved_step = step

    def fail(self, what: str) -> None:
        # The data passed input_pipeline.check_stores (no NaN or inf in any episode): the
        # optimisation diverged.
        last = ("no full checkpoint was saved" if self.saved_step is None
                else f"the last full checkpoint is step {self.saved_step}")
        fix = "a lower --config.optim.learning_rate (or --config.optim.grad_clip_norm)"
        if self.kept:
            where = f"train with {fix} into a new --workdir"
        else:  # nothing saved: the workdir takes the corrected config
            where = f"rerun with {fix} (the same --workdir {self.workdir} takes it)"
        raise NonFiniteError(f"{what}: stopped before saving it ({last}); the data passed its "
                             f"checks, so the run diverged: {where}")


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> dict:
    """Trains config.task into `workdir`, resuming from its latest checkpoint if it has one.

    Writes checkpoints/ and best/ (see jaxkart.checkpoints), metrics.jsonl and
    learning_curves.png. Returns the last validation metrics {"val/loss": ..., ...}.
    """
    if not workdir:
        raise ConfigError("--workdir is required")
    workdir = Path(workdir)
    config = checkpoints.upgrade_config(config)  # every field there: the code reads them all
    validate_config(config)
    resume = checkpoints.check_workdir(workdir, config)
    main = distributed.is_main()  # writes the run's files; the others compute alongside
    processes = jax.process_count()

    # --- data, devices, model: all checked before the workdir is written -------------------
    # The data first (cheap): every episode's files, shapes and values (no NaN or inf), the
    # frames' shape against model.image_shape.
    splits = input_pipeline.create_splits(config)
    mesh = make_mesh(config.num_devices)
    if (mesh.devices.size > 1 and config.model.conv_impl == "fast"
            and not tasks.get(config.task).frozen_encoder(config)):
        logging.warning(
            "model.conv_impl=fast computes kernel gradients in a loop over batch chunks, which "
            "XLA does not split over the %d devices (each gathers the whole batch's "
            "activations): --config.model.conv_impl=xla splits them (the same parameters; "
            "docs/scaling.md)", mesh.devices.size)
    put = batch_putter(mesh)
    task = make_task(config, mesh)
    replicated = NamedSharding(mesh, PartitionSpec())
    restoring = resume and checkpoints.has_checkpoint(workdir)
    if restoring:  # only the structure: the values come from the checkpoint
        state, encoder = jax.eval_shape(functools.partial(
            create_train_state, config, task, load_init=False))
    else:
        state, encoder = create_train_state(config, task)
    distributed.barrier("jaxkart: workdir checked")  # by all, before process 0 writes it
    if main:
        checkpoints.init_workdir(workdir, config)
    distributed.barrier("jaxkart: workdir written")

    # --- resume ----------------------------------------------------------------------------
    ckpt = checkpoints.Checkpoints(workdir, config.train.keep_checkpoints)
    best_val_loss, val_metrics, data_state = ckpt.best_val_loss(), {}, None
    if restoring:  # the newest intact checkpoint (a damaged one is moved aside, with a line)
        restored, data_state, progress = ckpt.restore(checkpoints.abstract_like(
            _checkpoint_tree(state, encoder), replicated))
        state, encoder = TrainState(**restored["state"]), restored["encoder"]
        best_val_loss = min(best_val_loss, progress.get("best_val_loss", math.inf))
        logging.info("resumed from step %d of %s", int(state.step), workdir)
    elif processes == 1:
        state = jax.device_put(state, replicated)
    else:  # the frozen encoder too (saved with the state); put from host memory: a device
        # array put onto other processes' devices makes arrays Orbax cannot save (jax 0.10.2)
        state, encoder = jax.device_put(jax.device_get((state, encoder)), replicated)

    # --- data --------------------------------------------------------------------------------
    if encoder is not None:  # the same splits, reading cached embeddings instead of images
        episodes = splits.train_episodes + splits.val_episodes
        if config.embedding_cache == "memory":
            cache_dir = None
        elif config.embedding_cache == "disk":
            cache_dir = str(workdir / "embeddings")
        else:  # a directory shared by runs: one subdirectory per encoder
            cache_dir = str(Path(config.embedding_cache) / _fingerprint(encoder)[:16])
        # Several processes: each on its own device (a global array would need them all); a
        # cache on disk is written by process 0, then read by the others.
        own = encoder if processes == 1 else jax.device_get(encoder)
        if main or cache_dir is None:
            embeddings = compute_embeddings(episodes, own, config.model, cache_dir=cache_dir,
                                            progress=config.train.progress_bar and main)
        distributed.barrier("jaxkart: embeddings cached")
        if not main and cache_dir is not None:  # all there now: this reads none
            embeddings = compute_embeddings(episodes, own, config.model, cache_dir=cache_dir)
        splits = input_pipeline.create_splits(config, embeddings)
    logging.info("%d training / %d validation episodes, %d / %d examples",
                 len(splits.train_episodes), len(splits.val_episodes),
                 len(splits.train), len(splits.val))
    # each process its own rows of every batch (one process: all of them)
    shard = {} if processes == 1 else dict(shard_index=jax.process_index(),
                                           shard_count=processes)
    train_iter = input_pipeline.train_iterator(config, splits.train, **shard)
    if data_state is not None:
        train_iter.set_state(data_state)
    writer = metrics_lib.MetricsWriter(workdir / metrics_lib.METRICS_FILE, enabled=main)
    start_step = int(state.step)
    writer.truncate_after(start_step)

    def redraw():  # the plots are a function of metrics.jsonl
        if main:
            metrics_lib.plot_learning_curves(writer.path, workdir / metrics_lib.PLOT_FILE)
            metrics_lib.write_tensorboard(writer.path, workdir / metrics_lib.TENSORBOARD_DIR)

    # --- train -----------------------------------------------------------------------------
    total = config.train.steps
    bar = None
    if config.train.progress_bar and main:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=start_step, desc=config.task, dynamic_ncols=True)
    # Throughput counts the steps timed since interval_start; the first step of a process
    # compiles, so timing starts at its end.
    history, timed_steps, timesteps, interval_start = [], 0, 0.0, None
    step = start_step
    guard = _FiniteGuard(workdir, start_step if restoring else None)
    try:
        while step < total:
            batch = next(train_iter)
            state, step_metrics = train_step(state, put(batch), task)
            step += 1
            history.append(step_metrics)
            guard.add(step, step_metrics)
            if interval_start is None:
                jax.block_until_ready(step_metrics)
                interval_start = time.perf_counter()
            else:
                timed_steps += 1
                timesteps += float(np.sum(batch["mask"]))
            if bar is not None:
                bar.update(1)

            if step % config.train.log_every == 0 or step == total:
                guard.check_steps()
                means = _fetch_mean(history)
                elapsed = max(time.perf_counter() - interval_start, 1e-9)
                record = {f"train/{k}": v for k, v in means.items() if k != "learning_rate"}
                record["perf/learning_rate"] = means["learning_rate"]
                if timed_steps:  # every process's timesteps (its own rows of each batch)
                    timesteps = distributed.sum_over_processes(timesteps)
                    record["perf/timesteps_per_s"] = timesteps / elapsed
                    record["perf/steps_per_s"] = timed_steps / elapsed
                writer.write(step, record)
                if bar is not None and timed_steps:
                    bar.set_postfix(loss=f"{means['loss']:.4f}",
                                    ts_per_s=f"{record['perf/timesteps_per_s']:.0f}")
                history, timed_steps, timesteps = [], 0, 0.0
                interval_start = time.perf_counter()

            if step % config.train.eval_every == 0 or step == total:
                guard.check_steps()
                val = evaluate(state, task, input_pipeline.eval_batches(
                    splits.val, batch_size=config.data.batch_size,
                    max_batches=config.train.max_eval_batches, **shard), put)
                val_metrics = {f"val/{k}": v for k, v in val.items()}
                writer.write(step, val_metrics)
                guard.check_val(step, val["loss"])
                if val["loss"] < best_val_loss:
                    best_val_loss = val["loss"]
                    guard.check_model(step, inference_variables(state, encoder))
                    ckpt.save_best(step, inference_variables(state, encoder), config,
                                   val["loss"])
                    guard.saved()
                redraw()
                if bar is not None:
                    bar.write(f"step {step}: val/loss {val['loss']:.5f} (best {best_val_loss:.5f})")
                interval_start = time.perf_counter()  # keep validation out of throughput
            elif config.train.plot_every and step % config.train.plot_every == 0:
                redraw()

            if step % config.train.checkpoint_every == 0 or step == total:
                guard.check_steps()
                guard.check_model(step, inference_variables(state, encoder))
                ckpt.save(step, _checkpoint_tree(state, encoder), train_iter.get_state(),
                          config, {"best_val_loss": best_val_loss})
                guard.saved(step)
    finally:
        ckpt.wait()
        ckpt.close()
        if bar is not None:
            bar.close()
        if hasattr(train_iter, "close"):
            train_iter.close()
    return {**val_metrics, "step": step}


def _checkpoint_tree(state: TrainState, encoder: Mapping | None) -> dict:
    """What a full checkpoint stores: the train state and the frozen encoder (if any)."""
    return {"state": state._asdict(), "encoder": encoder}
