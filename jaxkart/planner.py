"""The image-based aim-point planner: the paper's own kind of baseline.

A CNN predicts, from the kart's frame alone, the screen aim point (x, y in [-1, 1]) that the
coach drives with (`controllers.coach_action`); at evaluation the coach's heuristic then drives
from the predicted aim point instead of the exact one::

    planner = make_planner_fn(config, variables)   # config, variables: load_for_inference
    aim = planner.predict(obs["image"])              # float32 [2]
    action = planner.act(obs)                        # coach_action(aim, |velocity|, drift)

The model is the reference encoder (`models.Encoder`, named "encoder" as in the DT and the
autoencoder, so its variables can initialise either) and a Dense(2) + tanh head on the
128-d embedding. The reference's planner decodes a 1-channel heatmap and takes its soft-argmax;
a regression head on the embedding is simpler and fits the same targets.
"""

from __future__ import annotations

from collections.abc import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxkart import controllers, models


class Planner(nn.Module):
    """uint8 images [N, H, W, 3] -> aim points float32 [N, 2] in [-1, 1] (x right, y up)."""

    config: object  # the model ConfigDict (models.default_model_config fields)

    def setup(self):
        self.encoder = models.Encoder(self.config)
        self.head = nn.Dense(2, name="head")

    def __call__(self, images, *, train: bool, mask=None):
        return jnp.tanh(self.head(self.encoder(images, train=train, mask=mask)))


def init_planner_variables(config, rng: jax.Array, batch_size: int = 1) -> dict:
    """Initial Planner variables {"params", "batch_stats"}."""
    images = jnp.zeros((batch_size, *config.image_shape), jnp.uint8)
    return models._compile_and_run_init(  # the models' init helper (fast compile on CPU)
        lambda rng: Planner(config).init(rng, images, train=False), rng)


def predict_aim(variables: Mapping, images: jax.Array, *, config) -> jax.Array:
    """Eval-mode aim points float32 [..., 2] of uint8 images [..., H, W, 3] (jit it)."""
    lead = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:])
    out = Planner(config).apply(variables, flat, train=False)
    return out.reshape(*lead, 2)


class PlannerPolicy:
    """Host side: one jitted call per frame predicts the aim point; the coach drives from it.

    Args:
      config: the run's config (or its model config), as `checkpoints.load_for_inference`
        returns it.
      variables: the planner's {"params", "batch_stats"}.
      drift: let the coach's heuristic drift (the "no drift" coach never does).
    """

    def __init__(self, config, variables: Mapping, drift: bool = True):
        self.model_config = config.model if "model" in config else config
        self.variables = jax.device_put(dict(variables))
        self.drift = bool(drift)
        self.image_shape = tuple(int(x) for x in self.model_config.image_shape)
        model_config = self.model_config
        self._predict = jax.jit(lambda v, image: predict_aim(v, image, config=model_config))

    def predict(self, image: np.ndarray) -> np.ndarray:
        """The aim point float32 [2] of one uint8 frame [H, W, 3]."""
        image = np.asarray(image, np.uint8)
        if image.shape != self.image_shape:
            raise ValueError(f"the planner was trained on {self.image_shape} frames, got "
                             f"{image.shape}")
        return np.asarray(self._predict(self.variables, image), np.float32)

    def act(self, obs: Mapping) -> dict:
        """The coach's action from the predicted aim point and the kart's speed."""
        speed = float(np.linalg.norm(obs["velocity"]))
        return controllers.coach_action(self.predict(obs["image"]), speed, self.drift)


def make_planner_fn(config, variables: Mapping, drift: bool = True) -> PlannerPolicy:
    """A `PlannerPolicy` (see there); compiles on its first frame."""
    return PlannerPolicy(config, variables, drift=drift)
