"""The driving policy: a trained Decision Transformer acting one game step at a time.

`make_policy_fn(config, variables, target_return=...)` returns a host-side `Policy`; each
`act(obs)` calls ONE jit-compiled pure function with fixed shapes (compiled once per policy)::

    policy.reset()                      # new episode, rtg_0 = target_return
    while not done:
        action = policy.act(obs)        # {"steer": float, "acceleration": float, "drift": 0/1, "brake": 0/1}
        obs, reward, done, ... = env.step(action)
        policy.observe(reward)          # rtg_{t+1} = rtg_t - r_t

Per-step cost does not grow with the step number; the new frame is encoded once:
- whole-episode context (config.model.context_length >= max_steps): a key/value cache of the
  whole episode (`models.init_cache`, `DecisionTransformer.decode_step`). Nothing is evicted,
  so it is exact: the action equals the training forward pass (eval mode) on the whole history.
- K-window context (context_length = K < max_steps): buffers of the last K steps' state
  embeddings, returns-to-go, actions and timesteps; each step reruns the transformer over them
  (left-padded with a mask at the start, as training's windows are), never the image encoder.

`NaivePolicy` is the reference's approach, for benchmarking only: every step reruns the whole
history (every image) through the training forward pass.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jaxkart import models

_ACTION_INDEX = {name: i for i, name in enumerate(models.ACTION_NAMES)}


def _model_config(config):
    """The model's ConfigDict from a full experiment config (config.model) or a model config."""
    return config.model if "model" in config else config


def outputs_to_action(outputs: dict, model_config, drift_threshold: float = 0.0) -> jax.Array:
    """Model outputs (each [...]) -> the executed action [..., 4] (steer, accel, drift, brake).

    Predicted steer is used as it is, and acceleration too unless
    `model_config.acceleration_threshold` T > 0: then it is 1 where the output exceeds T, else
    0; predicted drift is logit > `drift_threshold` (0: probability > 1/2; below 0 drifts more
    often), brake logit > 0; actions not in `model_config.predict` take their `fixed_actions`
    value.
    """
    predict, fixed = model_config.predict, model_config.fixed_actions
    threshold = float(model_config.acceleration_threshold)
    acceleration = outputs["acceleration"]
    if threshold > 0:
        acceleration = (acceleration > threshold).astype(jnp.float32)
    values = {
        "steer": outputs["steer"],
        "acceleration": acceleration,
        "drift": (outputs["drift_logit"] > drift_threshold).astype(jnp.float32),
        "brake": (outputs["brake_logit"] > 0).astype(jnp.float32),
    }
    shape = outputs["steer"].shape
    return jnp.stack([values[name] if name in predict
                      else jnp.full(shape, fixed[name], jnp.float32)
                      for name in models.ACTION_NAMES], axis=-1)


def _action_dict(packed: np.ndarray) -> dict:
    """The first 4 entries of a packed step result -> the env's action dict."""
    return {"steer": float(packed[0]), "acceleration": float(packed[1]),
            "drift": int(packed[2] > 0.5), "brake": int(packed[3] > 0.5)}


RAW_OUTPUTS = ("steer", "acceleration", "drift_logit", "brake_logit")


def _pack(action, outputs):
    """[8]: the executed action (4) then the raw outputs (steer, accel, drift/brake logits);
    [10] with an aim head: then its aim point (x, y)."""
    raw = jnp.stack([outputs[name] for name in RAW_OUTPUTS], axis=-1)
    parts = [action, raw] + ([outputs["aim"]] if "aim" in outputs else [])
    return jnp.concatenate(parts, axis=-1)[0]


def _raw_outputs(packed: np.ndarray) -> dict:
    """A packed step result -> its raw outputs (`last_outputs`): floats, "aim" a [2] list."""
    out = dict(zip(RAW_OUTPUTS, packed[4:8].tolist(), strict=True))
    if len(packed) > 8:
        out["aim"] = packed[8:10].tolist()
    return out


def _frame_batch(model_config, image, velocity, rotation):
    """One observation -> a [1, 1] batch for `embed_states`."""
    return {"images": image[None, None], "velocity": velocity[None, None].astype(jnp.float32),
            "rotation": rotation[None, None].astype(jnp.float32),
            "mask": jnp.ones((1, 1), bool)}


def init_policy_state(model_config, *, max_steps: int, window: int | None) -> dict:
    """The device-side context of an empty episode (fixed shapes).

    Always: prev_action [1, 4] (a_{t-1}, executed). Whole-episode (window None): cache from
    `models.init_cache` (S = 3 * max_steps + 1 slots). K-window: states [1, K, D],
    returns_to_go [1, K], actions [1, K, 4], timesteps [1, K] int32, mask [1, K] (newest last).
    """
    state = {"prev_action": jnp.zeros((1, len(models.ACTION_NAMES)), jnp.float32)}
    if window is None:
        state["cache"] = models.init_cache(model_config, 1, max_steps)
    else:
        k = window
        state.update(
            states=jnp.zeros((1, k, model_config.embed_dim), jnp.float32),
            returns_to_go=jnp.zeros((1, k), jnp.float32),
            actions=jnp.zeros((1, k, len(models.ACTION_NAMES)), jnp.float32),
            timesteps=jnp.zeros((1, k), jnp.int32),
            mask=jnp.zeros((1, k), bool))
    return state


def policy_step(model_config, variables, state, image, velocity, rotation, returns_to_go, step,
                *, window: int | None, drift_threshold: float = 0.0):
    """One pure policy step: (state, o_t, rtg_t, t) -> (packed [8], next state).

    image uint8 [H, W, 3]; velocity [3]; rotation [4]; returns_to_go float32 scalar (unscaled);
    step int32 scalar t (also the timestep). packed = executed action (4) + raw outputs (4).
    """
    model = models.DecisionTransformer(model_config)
    dt = models.DecisionTransformer
    frame = _frame_batch(model_config, image, velocity, rotation)
    s_t = model.apply(variables, frame, train=False, method=dt.embed_states)[:, 0]  # [1, D]
    rtg = jnp.reshape(returns_to_go, (1,)).astype(jnp.float32)
    t = jnp.reshape(step, (1,)).astype(jnp.int32)
    state = dict(state)
    if window is None:
        outputs, state["cache"] = model.apply(
            variables, s_t, rtg, t, state["prev_action"], jnp.maximum(t - 1, 0), state["cache"],
            step, method=dt.decode_step)
    else:
        def push(buffer, new):  # drop the oldest step, append the newest: [1, K, ...]
            return jnp.concatenate([buffer[:, 1:], new[:, None].astype(buffer.dtype)], axis=1)
        # a_{t-1} belongs to the step that is now second newest; a_t is unknown (and unused:
        # the prediction at t is read from s_t's token, before a_t's).
        actions = state["actions"].at[:, -1].set(state["prev_action"])
        state.update(
            states=push(state["states"], s_t),
            returns_to_go=push(state["returns_to_go"], rtg),
            actions=push(actions, jnp.zeros_like(state["prev_action"])),
            timesteps=push(state["timesteps"], t),
            mask=push(state["mask"], jnp.ones((1,), bool)))
        last = model.apply(variables, state["states"], state, train=False, last_only=True,
                           method=dt.predict_from_states)
        outputs = {name: value[:, -1] for name, value in last.items()}
    action = outputs_to_action(outputs, model_config, drift_threshold)
    state["prev_action"] = action
    return _pack(action, outputs), state


def _init_context(pol, config, variables, target_return, max_steps, drift_threshold,
                  drift_sample: bool = False, drift_band: float = 0.0,
                  acceleration_threshold: float | None = None) -> None:
    """What Policy and NaivePolicy share: model config, variables, target, max_steps, window,
    the drift threshold, whether drift is sampled, the band a sampled draw stays in, and the
    acceleration decision's threshold (None: the model config's)."""
    if float(drift_band) < 0 or (float(drift_band) and not drift_sample):
        raise ValueError(f"drift_band must be >= 0, and applies with drift_sample only, not "
                         f"{drift_band} (drift_sample={drift_sample})")
    pol.drift_band = float(drift_band)
    pol.model_config = _model_config(config)
    if acceleration_threshold is not None:
        if not 0.0 <= float(acceleration_threshold) < 1.0:
            raise ValueError(f"acceleration_threshold must be in [0, 1), not "
                             f"{acceleration_threshold}")
        pol.model_config = pol.model_config.copy_and_resolve_references()
        with pol.model_config.unlocked():
            pol.model_config.acceleration_threshold = float(acceleration_threshold)
    pol.variables = variables
    pol.target_return = float(target_return)
    pol.drift_threshold = float(drift_threshold)
    pol.drift_sample = bool(drift_sample)  # its generator: reset(seed=...)
    pol.max_steps = int(max_steps or pol.model_config.max_timestep)
    k = int(pol.model_config.context_length)
    pol.window = None if k >= pol.max_steps else k


class Policy:
    """Host-side driver of the jitted `policy_step`; see the module docstring.

    Attributes: `mode` ("kv_cache" or "window"), `num_traces` (how often the step function was
    traced: 1 after the first act), `last_outputs` (the raw model outputs of the last act).
    """

    def __init__(self, config, variables, *, target_return: float, max_steps: int | None = None,
                 drift_threshold: float = 0.0, drift_sample: bool = False,
                 drift_band: float = 0.0, acceleration_threshold: float | None = None):
        _init_context(self, config, variables, target_return, max_steps, drift_threshold,
                      drift_sample, drift_band, acceleration_threshold)
        k = int(self.model_config.context_length)
        self.mode = "kv_cache" if self.window is None else "window"
        if self.window is not None and self.window > 256:
            warnings.warn(f"context_length {k} < max_steps {self.max_steps}: a {k}-step window is "
                          "recomputed every step; pass max_steps <= context_length for the exact "
                          "kv cache", stacklevel=3)
        self.num_traces = 0

        def step_fn(variables, state, image, velocity, rotation, returns_to_go, step,
                    drift_threshold):
            self.num_traces += 1  # runs only while tracing
            return policy_step(self.model_config, variables, state, image, velocity, rotation,
                               returns_to_go, step, window=self.window,
                               drift_threshold=drift_threshold)

        # The context is donated: the cache is updated in place, not copied every step.
        self._step = jax.jit(step_fn, donate_argnums=(1,))
        self.reset()

    def reset(self, target_return: float | None = None, seed: int | None = None) -> None:
        """Starts a new episode; `target_return` (default: the policy's) is rtg_0; `seed`
        seeds the sampled drift (drift_sample; the same seed, the same draws)."""
        if target_return is not None:
            self.target_return = float(target_return)
        _reset_drift_rng(self, seed)
        self.returns_to_go = self.target_return
        self.t = 0
        self.last_outputs = None
        self._state = init_policy_state(self.model_config, max_steps=self.max_steps,
                                        window=self.window)

    def act(self, obs: dict) -> dict:
        """obs: image uint8 [96, 128, 3], velocity [3], rotation [4] -> the action dict."""
        if self.t >= self.max_steps:
            raise RuntimeError(f"episode longer than the policy's max_steps={self.max_steps}")
        packed, self._state = self._step(
            self.variables, self._state, np.asarray(obs["image"], np.uint8),
            np.asarray(obs["velocity"], np.float32), np.asarray(obs["rotation"], np.float32),
            np.float32(self.returns_to_go), np.int32(self.t), _drift_threshold(self))
        packed = np.asarray(packed)
        self.last_outputs = _raw_outputs(packed)
        self.t += 1
        return _action_dict(packed)

    def observe(self, reward: float) -> None:
        """Lowers the target by the reward of the last action: rtg_{t+1} = rtg_t - r_t."""
        self.returns_to_go -= float(reward)

    def override_action(self, action: dict) -> None:
        """Records `action` (an env action dict), not the prediction, as the last step's action.

        For a step whose executed action was not the policy's (e.g. the evaluation's start
        perturbation): the context then holds what was really done. Call it after `act`.
        """
        if self.t == 0:
            raise RuntimeError("override_action() before the first act()")
        executed = np.array([[float(action["steer"]), float(action["acceleration"]),
                              float(action["drift"]), float(action["brake"])]], np.float32)
        self._state["prev_action"] = jnp.asarray(executed)


def _reset_drift_rng(pol, seed: int | None) -> None:
    pol.drift_rng = np.random.default_rng([0 if seed is None else int(seed), 0xD51F7])


def _drift_threshold(pol) -> np.float32:
    """This step's drift threshold: the fixed one, or with drift_sample the fixed one plus the
    logit of u ~ U(0, 1) (drift with probability sigmoid(logit - threshold)). With a drift_band
    B > 0 that draw is clipped to [-B, B]: a logit more than B above the threshold always
    drifts, more than B below never, and only the decisions in between are drawn."""
    if not pol.drift_sample:
        return np.float32(pol.drift_threshold)
    u = float(pol.drift_rng.uniform())
    offset = np.log(u) - np.log1p(-u) if u > 0 else -np.inf
    if pol.drift_band:
        offset = float(np.clip(offset, -pol.drift_band, pol.drift_band))
    return np.float32(pol.drift_threshold + offset)


def make_policy_fn(config, variables, *, target_return: float,
                   max_steps: int | None = None, drift_threshold: float = 0.0,
                   drift_sample: bool = False, drift_band: float = 0.0,
                   acceleration_threshold: float | None = None) -> Policy:
    """A `Policy` for `variables` {"params", "batch_stats"} of `config` (full or model config).

    max_steps: the longest episode (default config.model.max_timestep); it sizes the kv cache and
    decides the mode: whole-episode cache if context_length >= max_steps, else a K window.
    With a frozen encoder, variables must hold the encoder too (params/batch_stats "encoder").
    drift_threshold: drift when the drift logit exceeds it (0: the trained classifier's 1/2).
    drift_sample: drift with the predicted probability instead (each step a draw from a
    generator seeded by `reset(seed=...)`, so an episode replays exactly).
    drift_band: with drift_sample, B > 0 draws only the decisions whose logit is within B of
    the threshold; the others are taken as without sampling (0: every decision drawn).
    acceleration_threshold: T in (0, 1) makes the acceleration full where the head's output
    exceeds T, none elsewhere; 0: the output as it is; None: the model config's.
    """
    return Policy(config, variables, target_return=target_return, max_steps=max_steps,
                  drift_threshold=drift_threshold, drift_sample=drift_sample,
                  drift_band=drift_band, acceleration_threshold=acceleration_threshold)


def make_policy_fn_from_checkpoint(checkpoint_dir, *, target_return: float,
                                   max_steps: int | None = None, which: str = "best",
                                   drift_threshold: float = 0.0) -> Policy:
    """`make_policy_fn` on `jaxkart.checkpoints.load_for_inference(checkpoint_dir, which)`.

    checkpoint_dir: a training run's workdir; which: "best" (validation loss) or "latest".
    """
    from jaxkart import checkpoints  # lazily: the training side owns the checkpoint format

    config, variables = checkpoints.load_for_inference(checkpoint_dir, which)
    return make_policy_fn(config, variables, target_return=target_return, max_steps=max_steps,
                          drift_threshold=drift_threshold)


def _bucket(n: int, minimum: int = 16) -> int:
    return max(minimum, 1 << (n - 1).bit_length())


class NaivePolicy:
    """The reference's inference, for benchmarking: each step reruns the history.

    Every `act` runs the training forward pass (eval mode) over the whole history so far (or
    the last K steps for a K-window config), re-encoding every image. Histories are padded at
    the end to the next power of two so that only ~log2(max_steps) shapes are compiled; the cost
    still grows with the step number, as in the reference. Same interface as `Policy`.
    """

    def __init__(self, config, variables, *, target_return: float, max_steps: int | None = None,
                 drift_threshold: float = 0.0, acceleration_threshold: float | None = None):
        _init_context(self, config, variables, target_return, max_steps, drift_threshold,
                      acceleration_threshold=acceleration_threshold)
        model = models.DecisionTransformer(self.model_config)
        self._forward = jax.jit(functools.partial(model.apply, train=False))
        self.reset()

    def reset(self, target_return: float | None = None, seed: int | None = None) -> None:
        if target_return is not None:
            self.target_return = float(target_return)
        _reset_drift_rng(self, seed)
        self.returns_to_go = self.target_return
        self.history = {k: [] for k in ("images", "velocity", "rotation", "actions",
                                        "returns_to_go")}
        self.t = 0

    def act(self, obs: dict) -> dict:
        h = self.history
        h["images"].append(np.asarray(obs["image"], np.uint8))
        h["velocity"].append(np.asarray(obs["velocity"], np.float32))
        h["rotation"].append(np.asarray(obs["rotation"], np.float32))
        h["returns_to_go"].append(np.float32(self.returns_to_go))
        h["actions"].append(np.zeros(len(models.ACTION_NAMES), np.float32))  # a_t: unused
        start = 0 if self.window is None else max(0, self.t + 1 - self.window)
        n = self.t + 1 - start
        size = _bucket(n) if self.window is None else self.window
        batch = {key: _pad_end(np.stack(values[start:]), size)[None]
                 for key, values in h.items()}
        batch["timesteps"] = _pad_end(np.arange(start, self.t + 1, dtype=np.int32), size)[None]
        batch["mask"] = (np.arange(size) < n)[None]
        outputs = self._forward(self.variables, batch)
        outputs = {name: value[:, n - 1] for name, value in outputs.items()}
        action = np.asarray(outputs_to_action(outputs, self.model_config,
                                              _drift_threshold(self)))[0]
        h["actions"][-1] = action
        self.t += 1
        return _action_dict(action)

    def observe(self, reward: float) -> None:
        self.returns_to_go -= float(reward)


def _pad_end(x: np.ndarray, size: int) -> np.ndarray:
    return np.concatenate([x, np.zeros((size - len(x), *x.shape[1:]), x.dtype)])
