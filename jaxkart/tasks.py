"""The training tasks of config.task: each one's model, examples, loss and variables.

  "dt":          sequences -> DecisionTransformer -> MSE (steer, acceleration) and
                 BCE-with-logits (drift, brake) of the predicted actions, masked. Behaviour
                 cloning is this task with model.condition_on_return = False (same network).
  "autoencoder": frames -> AutoEncoder -> MSE against the frame (encoder pretraining).
  "planner":     frames -> Planner -> MSE against the stored aim points (jaxkart.planner), and
                 with loss.planner_steer_speed > 0 against the coach's steer they give.

Each is one `Task` in `TASKS`; the training loop, the input pipeline and the checkpoints ask
`get(config.task)` instead of branching on the name::

    task = tasks.get(config.task)
    model = task.model(config.model)                    # a Flax module
    loss_sums = task.loss_sums(config)                  # (outputs, batch) -> (sums, count)
    outputs = model.apply(variables, task.model_inputs(batch), train=False)

Every loss is returned as masked sums and the mask count, so validation can add them up over
many batches exactly; a step's loss term is sum / count, weighted by `task.loss_weights`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import optax

from jaxkart import input_pipeline, models
from jaxkart import planner as planner_lib

LossSums = Callable[[Any, Mapping[str, jax.Array]], tuple[dict[str, jax.Array], jax.Array]]


# ----------------------------------------------------------------------------------------------
# Losses: pure functions of (outputs, batch), each a dict of masked sums and the mask count.

def dt_loss_sums(outputs: Mapping[str, jax.Array], batch: Mapping[str, jax.Array],
                 predict: Iterable[str]) -> tuple[dict[str, jax.Array], jax.Array]:
    """Masked sums of the per-step losses of the predicted actions, and the number of steps.

    outputs: the DT's dict of [B, T]; batch["actions"] [B, T, 4], batch["mask"] [B, T], and
    optionally batch["loss_weights"] [B, T] (then the count is the sum of the weights) and
    batch["drift_weights"] [B, T] (the drift loss's own, data.drift_onset_weight).
    MSE for steer and acceleration, BCE-with-logits for drift and brake (targets in {0, 1});
    "aim" (model.aim_head): the squared error of outputs["aim"] [B, T, 2] against
    batch["aim_points"], the mean of x and y.
    """
    mask = batch["mask"].astype(bool)
    # The targets: the executed actions, or the coach's labels (data.action_labels).
    actions = batch.get("target_actions", batch["actions"]).astype(jnp.float32)
    per_step = {
        "steer": lambda: jnp.square(outputs["steer"] - actions[..., 0]),
        "acceleration": lambda: jnp.square(outputs["acceleration"] - actions[..., 1]),
        "drift": lambda: optax.sigmoid_binary_cross_entropy(outputs["drift_logit"],
                                                            actions[..., 2]),
        "brake": lambda: optax.sigmoid_binary_cross_entropy(outputs["brake_logit"],
                                                            actions[..., 3]),
        "aim": lambda: jnp.mean(jnp.square(outputs["aim"]
                                           - batch["aim_points"].astype(jnp.float32)), axis=-1),
    }
    # Per-step weights (data.advantage_horizon), else 1: a weighted mean over the real steps.
    weights = jnp.where(mask, batch.get("loss_weights", jnp.ones(mask.shape)).astype(jnp.float32),
                        0.0)
    # The drift loss as a drift macro's decision (data.drift_onset_weight), else 1.
    head_weights = {"drift": batch["drift_weights"].astype(jnp.float32)} if (
        "drift_weights" in batch) else {}
    # where, not multiply: whatever the model computes under the mask (even inf) adds nothing.
    sums = {name: jnp.sum(jnp.where(mask, weights * head_weights.get(name, 1.0)
                                    * per_step[name](), 0.0))
            for name in predict}
    return sums, jnp.sum(weights)


def autoencoder_loss_sums(reconstruction: jax.Array, batch: Mapping[str, jax.Array],
                          grayscale: bool) -> tuple[dict[str, jax.Array], jax.Array]:
    """Masked sum over frames of each frame's mean squared pixel error, and the frame count.

    reconstruction [N, H, W, C] in [0, 1]; batch["images"] uint8 [N, H, W, 3], batch["mask"] [N].
    """
    target = models.to_model_input(batch["images"], grayscale)
    per_frame = jnp.mean(jnp.square(reconstruction - target), axis=(1, 2, 3))
    mask = batch["mask"].astype(bool)
    return ({"reconstruction": jnp.sum(jnp.where(mask, per_frame, 0.0))},
            jnp.sum(mask.astype(jnp.float32)))


def planner_loss_sums(aim: jax.Array, batch: Mapping[str, jax.Array], steer_speed: float = 0.0
                      ) -> tuple[dict[str, jax.Array], jax.Array]:
    """Masked sums over frames of each frame's squared aim-point error (mean of x and y), and
    with steer_speed > 0 of the squared error of the coach's steer at that speed,
    tanh(steer_speed * aim_x); and the frame count.

    aim [N, 2] predicted; batch["aim_points"] float32 [N, 2], batch["mask"] [N]. The coach
    steers tanh(|v| aim_x): at 15 m/s an aim error of 0.05 near the centre is a steer error of
    0.6, which the aim MSE barely sees; the steer term weighs errors as the driving does.
    """
    target = batch["aim_points"].astype(jnp.float32)
    per_frame = jnp.mean(jnp.square(aim - target), axis=-1)
    mask = batch["mask"].astype(bool)
    sums = {"aim": jnp.sum(jnp.where(mask, per_frame, 0.0))}
    if steer_speed > 0:
        steer_error = jnp.square(jnp.tanh(steer_speed * aim[:, 0])
                                 - jnp.tanh(steer_speed * target[:, 0]))
        sums["steer"] = jnp.sum(jnp.where(mask, steer_error, 0.0))
    return sums, jnp.sum(mask.astype(jnp.float32))


# ----------------------------------------------------------------------------------------------
# The tasks.

class Task:
    """One value of config.task. Stateless: every method takes the (upgraded) config it needs.

    Attributes (set by each task):
      name: the config.task value.
      can_freeze_encoder: model.frozen_encoder may be True (the encoder is then trained
        elsewhere and its embeddings cached); otherwise the task trains the encoder itself.
      takes_init: config.init_from / init_encoder_from may start it from a trained checkpoint.
      flips_frames: its examples are single frames that data.horizontal_flip may mirror.
    """

    name: str
    can_freeze_encoder: bool
    takes_init: bool
    flips_frames: bool

    def model(self, model_config: ml_collections.ConfigDict) -> nn.Module:
        """The Flax module trained on `model_inputs(batch)`."""
        raise NotImplementedError

    def init_variables(self, model_config: ml_collections.ConfigDict, rng: jax.Array) -> dict:
        """Freshly initialised {"params", "batch_stats"} of the trained model."""
        raise NotImplementedError

    def expected_variables(self, model_config: ml_collections.ConfigDict) -> Any:
        """Shapes of the variables a checkpoint of this task holds for inference (a frozen
        encoder included)."""
        return jax.eval_shape(lambda r: self.init_variables(model_config, r),
                              jax.random.PRNGKey(0))

    def frozen_encoder(self, config: ml_collections.ConfigDict) -> bool:
        """Whether the encoder is frozen: trained elsewhere, its embeddings cached."""
        return self.can_freeze_encoder and bool(config.model.frozen_encoder)

    def model_inputs(self, batch: Mapping[str, jax.Array]) -> Any:
        """What `model.apply` takes from a batch."""
        return batch["images"]

    def loss_weights(self, config: ml_collections.ConfigDict) -> tuple[tuple[str, float], ...]:
        """(name, weight) of each loss term, in the order of the train/loss_<name> metrics."""
        raise NotImplementedError

    def loss_sums(self, config: ml_collections.ConfigDict) -> LossSums:
        """The loss, (outputs, batch) -> ({name: masked sum}, mask count), for `config`."""
        raise NotImplementedError

    def splits(self, config: ml_collections.ConfigDict,
               train_episodes: Sequence[input_pipeline.EpisodeRef],
               val_episodes: Sequence[input_pipeline.EpisodeRef],
               embeddings: Mapping | str | None = None) -> input_pipeline.Splits:
        """The training and validation sources of the split episodes."""
        raise NotImplementedError


class DecisionTransformerTask(Task):
    """Sequences of (return-to-go, state, action) -> the DT's predicted actions."""

    name = "dt"
    can_freeze_encoder = True
    takes_init = True
    flips_frames = False  # sequences: a mirrored frame would need mirrored actions and states

    def model(self, model_config):
        return models.DecisionTransformer(model_config)

    def init_variables(self, model_config, rng):
        return dict(models.init_variables(model_config, rng))

    def expected_variables(self, model_config):
        model_config = ml_collections.ConfigDict(model_config)
        model_config.frozen_encoder = False  # the inference variables carry the encoder
        return super().expected_variables(model_config)

    def model_inputs(self, batch):
        return batch

    def loss_weights(self, config):
        out = tuple((name, float(config.loss.weights[name])) for name in models.ACTION_NAMES
                    if name in config.model.predict)
        return out + ((("aim", float(config.loss.weights.aim)),) if config.model.aim_head else ())

    def loss_sums(self, config):
        return functools.partial(dt_loss_sums,
                                 predict=tuple(name for name, _ in self.loss_weights(config)))

    def splits(self, config, train_episodes, val_episodes, embeddings=None):
        return input_pipeline.sequence_splits(config, train_episodes, val_episodes, embeddings)


class AutoencoderTask(Task):
    """Frames -> their reconstruction (encoder pretraining)."""

    name = "autoencoder"
    can_freeze_encoder = False
    takes_init = False  # the first task trained: nothing to start from
    flips_frames = True

    def model(self, model_config):
        return models.AutoEncoder(model_config)

    def init_variables(self, model_config, rng):
        return dict(models.init_autoencoder_variables(model_config, rng))

    def loss_weights(self, config):
        return (("reconstruction", 1.0),)

    def loss_sums(self, config):
        return functools.partial(autoencoder_loss_sums, grayscale=bool(config.model.grayscale))

    def splits(self, config, train_episodes, val_episodes, embeddings=None):
        return input_pipeline.frame_splits(train_episodes, val_episodes)


class PlannerTask(Task):
    """Frames -> the aim point the coach drives with (the aim-point baseline)."""

    name = "planner"
    can_freeze_encoder = False
    takes_init = True  # e.g. the autoencoder's encoder (init_encoder_from)
    flips_frames = True  # the aim point is mirrored with the frame

    def model(self, model_config):
        return planner_lib.Planner(model_config)

    def init_variables(self, model_config, rng):
        return dict(planner_lib.init_planner_variables(model_config, rng))

    def loss_weights(self, config):
        steer = (("steer", 1.0),) if config.loss.planner_steer_speed > 0 else ()
        return (("aim", 1.0),) + steer

    def loss_sums(self, config):
        return functools.partial(planner_loss_sums,
                                 steer_speed=float(config.loss.planner_steer_speed))

    def splits(self, config, train_episodes, val_episodes, embeddings=None):
        input_pipeline.require_array(
            list(train_episodes) + list(val_episodes), "aim_points",
            "the planner learns the stored aim points: collect episodes with collect.py")
        return input_pipeline.frame_splits(train_episodes, val_episodes, aim_points=True)


TASKS: dict[str, Task] = {task.name: task for task in (
    DecisionTransformerTask(), AutoencoderTask(), PlannerTask())}


def get(name: str) -> Task:
    """The task called `name` (config.task); ValueError naming the known ones otherwise."""
    if name not in TASKS:
        raise ValueError(f"task must be one of {tuple(TASKS)}, not {name!r}")
    return TASKS[name]
