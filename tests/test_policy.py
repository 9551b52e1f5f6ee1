"""Tests of jaxkart.policy: the policy acts as the training forward pass would, compiled once,
at a per-step cost that does not grow with the step number."""

from __future__ import annotations

import functools

import jax
import ml_collections
import numpy as np
import pytest

from jaxkart import models, policy
from tests.conftest import tiny_config


def experiment_config(**model_overrides):
    config = ml_collections.ConfigDict()
    config.model = tiny_config(**model_overrides)
    return config


@functools.lru_cache(maxsize=1)
def trained_like_variables():
    """Initial variables made more sensitive to their inputs, as trained ones are.

    The same for every experiment_config (context_length and predict change no variable shapes).

    The BatchNorm running statistics move off (0, 1) and the transformer's weights grow 5x
    (GPT-2's 0.02 initialisation makes outputs nearly independent of rtg and past actions,
    which would let an off-by-one in the policy's context pass unnoticed).
    """
    variables = models.init_variables(tiny_config(), jax.random.key(0))
    stats = jax.tree_util.tree_map_with_path(
        lambda path, x: x + 0.3 if "mean" in jax.tree_util.keystr(path) else x * 2.0,
        variables["batch_stats"])

    def grow(path, x):
        name = jax.tree_util.keystr(path)
        return x * 5.0 if ("kernel" in name or "embedding" in name) and "encoder" not in name else x
    params = jax.tree_util.tree_map_with_path(grow, variables["params"])
    return {"params": params, "batch_stats": stats}


def random_observations(model_config, steps, seed=0):
    rng = np.random.default_rng(seed)
    return [{"image": rng.integers(0, 256, model_config.image_shape, dtype=np.uint8),
             "velocity": rng.normal(0, 10, 3).astype(np.float32),
             "rotation": rng.normal(0, 1, 4).astype(np.float32)} for _ in range(steps)]


def run_episode(pol, observations, seed=0):
    """Acts on every observation; returns the history the policy saw, as [T, ...] arrays."""
    rng = np.random.default_rng(seed + 1)
    history = {"images": [], "velocity": [], "rotation": [], "actions": [], "returns_to_go": [],
               "outputs": []}
    for obs in observations:
        history["returns_to_go"].append(pol.returns_to_go)
        action = pol.act(obs)
        history["outputs"].append(dict(pol.last_outputs))
        history["images"].append(obs["image"])
        history["velocity"].append(obs["velocity"])
        history["rotation"].append(obs["rotation"])
        history["actions"].append([action[k] for k in models.ACTION_NAMES])
        assert isinstance(action["steer"], float) and action["drift"] in (0, 1)
        assert action["brake"] == 0 and -1 <= action["steer"] <= 1
        pol.observe(float(rng.uniform(-1, 3)))
    out = {k: np.asarray(v, np.float32) for k, v in history.items() if k != "outputs"}
    out["images"] = np.asarray(history["images"], np.uint8)
    out["outputs"] = {k: np.array([o[k] for o in history["outputs"]])
                      for k in history["outputs"][0]}
    return out


def window_batch(history, start, stop, size):
    """Steps [start, stop) of a history as a [1, size] batch padded at the END."""
    n = stop - start
    batch = {}
    for key in ("images", "velocity", "rotation", "actions", "returns_to_go"):
        x = history[key][start:stop]
        batch[key] = np.concatenate([x, np.zeros((size - n, *x.shape[1:]), x.dtype)])[None]
    batch["timesteps"] = np.concatenate([np.arange(start, stop), np.zeros(size - n)]).astype(
        np.int32)[None]
    batch["mask"] = (np.arange(size) < n)[None]
    return batch


TOLERANCE = 2e-5  # float32 summation order differs between the cache and the forward pass


def assert_matches(policy_outputs, forward_outputs, t):
    for name, value in forward_outputs.items():
        np.testing.assert_allclose(policy_outputs[name], value, rtol=TOLERANCE, atol=TOLERANCE,
                                   err_msg=f"{name} at step {t}")


def assert_discriminates(forward, variables, batch, policy_outputs, index):
    """The comparison can fail: shifting the actions by one step moves the outputs >> tolerance."""
    shifted = dict(batch, actions=np.roll(batch["actions"], 1, axis=1))
    out = jax.tree_util.tree_map(np.asarray, forward(variables, shifted))
    gap = max(np.max(np.abs(out[k][0, index] - policy_outputs[k])) for k in out)
    assert gap > 20 * TOLERANCE, gap


@pytest.fixture(scope="module")
def kv_setup():
    config = experiment_config(context_length=64)
    variables = trained_like_variables()
    forward = jax.jit(functools.partial(models.DecisionTransformer(config.model).apply,
                                        train=False))
    return config, variables, forward


def test_kv_cache_policy_equals_training_forward(kv_setup):
    """Whole-episode context: each act equals the forward pass on the history up to t."""
    config, variables, forward = kv_setup
    steps = 24
    pol = policy.make_policy_fn(config, variables, target_return=40.0, max_steps=40)
    assert pol.mode == "kv_cache"
    history = run_episode(pol, random_observations(config.model, steps))
    batch = window_batch(history, 0, steps, steps)
    full = jax.tree_util.tree_map(np.asarray, forward(variables, batch))
    assert_discriminates(forward, variables, batch, history["outputs"], slice(None))
    for t in range(steps):
        assert_matches({k: v[t] for k, v in history["outputs"].items()},
                       {k: v[0, t] for k, v in full.items()}, t)
    for t in (0, 7, 15):  # the history truncated at t, end-padded: the same prediction at t
        cut = jax.tree_util.tree_map(np.asarray, forward(variables, window_batch(history, 0,
                                                                                 t + 1, steps)))
        assert_matches({k: v[t] for k, v in history["outputs"].items()},
                       {k: v[0, t] for k, v in cut.items()}, t)
    # Executed actions follow the outputs: drift is logit > 0, brake and unpredicted are fixed.
    np.testing.assert_allclose(history["actions"][:, 0], history["outputs"]["steer"], atol=1e-6)
    np.testing.assert_array_equal(history["actions"][:, 2],
                                  history["outputs"]["drift_logit"] > 0)
    assert pol.num_traces == 1


def test_window_policy_equals_training_forward_on_last_k_steps():
    """K-window context: each act equals the forward pass on the last K steps (or fewer)."""
    k = 6
    config = experiment_config(context_length=k, predict=("steer",))
    variables = trained_like_variables()
    forward = jax.jit(functools.partial(models.DecisionTransformer(config.model).apply,
                                        train=False))
    steps = 16
    pol = policy.make_policy_fn(config, variables, target_return=30.0, max_steps=100)
    assert pol.mode == "window"
    history = run_episode(pol, random_observations(config.model, steps, seed=3), seed=3)
    for t in range(steps):
        start = max(0, t + 1 - k)
        batch = window_batch(history, start, t + 1, k)
        out = forward(variables, batch)
        if t == steps - 1:
            assert_discriminates(forward, variables, batch,
                                 {n: v[t] for n, v in history["outputs"].items()}, t - start)
        assert_matches({name: v[t] for name, v in history["outputs"].items()},
                       {name: np.asarray(v)[0, t - start] for name, v in out.items()}, t)
    # Only steer is predicted: acceleration, drift and brake are the fixed values.
    np.testing.assert_array_equal(history["actions"][:, 1:], [[1.0, 0.0, 0.0]] * steps)
    assert pol.num_traces == 1


def test_drift_threshold_moves_the_executed_drift(kv_setup):
    """drift_threshold=L: drift is logit > L at every step; NaivePolicy drives the same."""
    config, variables, _ = kv_setup
    observations = random_observations(config.model, 12, seed=5)
    logits = run_episode(policy.make_policy_fn(config, variables, target_return=40.0,
                                               max_steps=40), observations)["outputs"]
    threshold = float(np.median(logits["drift_logit"]))
    history = run_episode(policy.make_policy_fn(config, variables, target_return=40.0,
                                                max_steps=40, drift_threshold=threshold),
                          observations)
    drifted = history["actions"][:, 2]
    np.testing.assert_array_equal(drifted, history["outputs"]["drift_logit"] > threshold)
    assert 0 < drifted.sum() < len(drifted)  # the threshold is not trivially passed
    naive = run_episode_naive(policy.NaivePolicy(config, variables, target_return=40.0,
                                                 max_steps=40, drift_threshold=threshold),
                              observations, seed=0)
    np.testing.assert_array_equal(naive[:, 2], drifted)
    for extreme, expected in ((-1e9, 1.0), (1e9, 0.0)):
        for make in (policy.make_policy_fn, policy.NaivePolicy):
            actions = run_episode_naive(make(config, variables, target_return=40.0,
                                             max_steps=40, drift_threshold=extreme),
                                        observations[:4], seed=0)
            np.testing.assert_array_equal(actions[:, 2], expected)


def test_an_acceleration_threshold_makes_the_throttle_a_decision(kv_setup):
    """acceleration_threshold=T: the executed acceleration is 1 where the head's output exceeds
    T, else 0 (as the policy's argument or the model config's); 0: the output as it is."""
    config, variables, _ = kv_setup
    assert "acceleration" in config.model.predict
    observations = random_observations(config.model, 12, seed=5)
    free = run_episode(policy.make_policy_fn(config, variables, target_return=40.0,
                                             max_steps=40), observations)
    raw = free["outputs"]["acceleration"]
    np.testing.assert_allclose(free["actions"][:, 1], raw, rtol=1e-6)  # continuous
    threshold = float(np.median(raw))
    decided = run_episode(policy.make_policy_fn(config, variables, target_return=40.0,
                                                max_steps=40, acceleration_threshold=threshold),
                          observations)
    raw = decided["outputs"]["acceleration"]
    np.testing.assert_array_equal(decided["actions"][:, 1], raw > threshold)
    assert 0 < decided["actions"][:, 1].sum() < len(observations)
    carried = config.copy_and_resolve_references()
    carried.model.acceleration_threshold = threshold  # a model trained with it drives so too
    again = run_episode(policy.make_policy_fn(carried, variables, target_return=40.0,
                                              max_steps=40), observations)
    np.testing.assert_array_equal(again["actions"], decided["actions"])
    naive = run_episode_naive(policy.NaivePolicy(carried, variables, target_return=40.0,
                                                 max_steps=40), observations, seed=0)
    np.testing.assert_array_equal(naive[:, 1], decided["actions"][:, 1])
    off = run_episode(policy.make_policy_fn(carried, variables, target_return=40.0, max_steps=40,
                                            acceleration_threshold=0.0), observations)
    np.testing.assert_allclose(off["actions"], free["actions"], rtol=1e-6)
    assert config.model.acceleration_threshold == 0.0  # the caller's config is left as it was
    with pytest.raises(ValueError, match="acceleration_threshold"):
        policy.make_policy_fn(config, variables, target_return=40.0, acceleration_threshold=1.5)


def test_sampled_drift_follows_the_predicted_probability_and_the_seed(kv_setup):
    """drift_sample: drift iff logit > logit(u_t), u_t the episode's seeded draws; one trace."""
    config, variables, _ = kv_setup
    observations = random_observations(config.model, 30, seed=7)
    pol = policy.make_policy_fn(config, variables, target_return=40.0, max_steps=40,
                                drift_sample=True)

    def episode(seed):
        pol.reset(target_return=40.0, seed=seed)
        return run_episode(pol, observations)

    first, again, other = episode(3), episode(3), episode(4)
    np.testing.assert_array_equal(first["actions"], again["actions"])  # a seed replays
    assert not np.array_equal(first["actions"][:, 2], other["actions"][:, 2])
    u = np.random.default_rng([3, 0xD51F7]).uniform(size=len(observations))
    expected = first["outputs"]["drift_logit"] > np.log(u) - np.log1p(-u)
    np.testing.assert_array_equal(first["actions"][:, 2], expected)
    assert 0 < first["actions"][:, 2].sum() < len(observations)
    assert pol.num_traces == 1  # the threshold is an input, not a constant of the trace


def test_a_drift_band_draws_only_the_near_even_decisions(kv_setup):
    """drift_band=B: the draw logit(u_t) clipped to [-B, B]; logits beyond B of 0 decide alone."""
    config, variables, _ = kv_setup
    observations = random_observations(config.model, 30, seed=7)
    free = policy.make_policy_fn(config, variables, target_return=40.0, max_steps=40)
    logits = run_episode(free, observations)["outputs"]["drift_logit"]
    band = float(np.median(np.abs(logits)))  # half the decisions inside the band
    pol = policy.make_policy_fn(config, variables, target_return=40.0, max_steps=40,
                                drift_sample=True, drift_band=band)
    pol.reset(target_return=40.0, seed=3)
    out = run_episode(pol, observations)
    u = np.random.default_rng([3, 0xD51F7]).uniform(size=len(observations))
    offset = np.clip(np.log(u) - np.log1p(-u), -band, band)
    np.testing.assert_array_equal(out["actions"][:, 2], out["outputs"]["drift_logit"] > offset)
    far = np.abs(out["outputs"]["drift_logit"]) > band
    assert far.any() and (~far).any()
    np.testing.assert_array_equal(out["actions"][far, 2], out["outputs"]["drift_logit"][far] > 0)
    with pytest.raises(ValueError, match="drift_band"):
        policy.make_policy_fn(config, variables, target_return=40.0, drift_band=1.0)


def test_compiles_once_across_episodes(kv_setup):
    config, variables, _ = kv_setup
    pol = policy.make_policy_fn(config, variables, target_return=40.0, max_steps=40)
    observations = random_observations(config.model, 5)
    first = run_episode(pol, observations)
    pol.reset(target_return=40.0)
    second = run_episode(pol, observations)
    np.testing.assert_allclose(first["actions"], second["actions"], atol=1e-6)
    pol.reset(target_return=10.0)
    run_episode(pol, observations[:2])
    assert pol.num_traces == 1
    # observe() lowered the target by exactly the two rewards run_episode gave.
    rewards = np.random.default_rng(1).uniform(-1, 3, 2)
    assert pol.returns_to_go == pytest.approx(10.0 - rewards.sum(), abs=1e-9)


def test_naive_policy_matches(kv_setup):
    """The benchmark's naive policy (rerun the history) acts as the cached policy does."""
    config, variables, _ = kv_setup
    observations = random_observations(config.model, 14, seed=5)
    cached = run_episode(policy.make_policy_fn(config, variables, target_return=40.0,
                                               max_steps=40), observations, seed=5)
    naive = run_episode_naive(policy.NaivePolicy(config, variables, target_return=40.0,
                                                 max_steps=40), observations, seed=5)
    np.testing.assert_allclose(cached["actions"][:, :2], naive[:, :2], atol=1e-4)


def run_episode_naive(pol, observations, seed):
    rng = np.random.default_rng(seed + 1)
    actions = []
    for obs in observations:
        action = pol.act(obs)
        actions.append([action[k] for k in models.ACTION_NAMES])
        pol.observe(float(rng.uniform(-1, 3)))
    return np.asarray(actions, np.float32)


@pytest.mark.parametrize("context_length", [400, 8])
def test_per_step_cost_does_not_grow(context_length):
    """Step ~200 runs the same compiled program on the same shapes as step ~5 (kv cache, and
    K window): the cost per step cannot grow with the step number. (Its wall-clock latency is
    the bench's to measure: python -m jaxkart.bench --parts policy.)"""
    config = experiment_config(context_length=context_length)
    variables = trained_like_variables()
    pol = policy.make_policy_fn(config, variables, target_return=100.0, max_steps=300)
    obs = random_observations(config.model, 1)[0]
    shapes = {}
    for t in range(215):
        pol.act(obs)
        pol.observe(1.0)
        if t in (5, 200):
            shapes[t] = jax.tree.map(lambda x: (x.shape, x.dtype), pol._state)
    assert shapes[5] == shapes[200]
    assert pol.num_traces == 1 and pol.t == 215


def test_policy_from_checkpoint(kv_setup, monkeypatch, tmp_path):
    """The wrapper hands load_for_inference's (config, variables) to make_policy_fn."""
    checkpoints = pytest.importorskip("jaxkart.checkpoints")
    config, variables, _ = kv_setup
    calls = []

    def fake_load(workdir, which="best"):
        calls.append((workdir, which))
        return config, variables
    monkeypatch.setattr(checkpoints, "load_for_inference", fake_load)
    pol = policy.make_policy_fn_from_checkpoint(tmp_path, target_return=5.0, max_steps=40,
                                                which="latest")
    assert calls == [(tmp_path, "latest")] and pol.mode == "kv_cache"
    assert set(pol.act(random_observations(config.model, 1)[0])) == {
        "steer", "acceleration", "drift", "brake"}


def test_policy_xla_flags_are_appended_once():
    from jaxkart.determinism import POLICY_XLA_FLAGS, with_policy_xla_flags

    assert with_policy_xla_flags(None) == POLICY_XLA_FLAGS
    flags = with_policy_xla_flags("--xla_dump_to=/tmp/x")
    assert flags == f"--xla_dump_to=/tmp/x {POLICY_XLA_FLAGS}"
    assert with_policy_xla_flags(flags) == flags


@pytest.mark.parametrize("context_length", [64, 6])
def test_overridden_actions_are_the_context(kv_setup, context_length):
    """Steps whose executed action was not the policy's (the start perturbation): the context
    holds the executed action, so later outputs equal the forward pass on those actions."""
    _, variables, forward = kv_setup
    config = experiment_config(context_length=context_length)
    steps = 10
    pol = policy.make_policy_fn(config, variables, target_return=40.0, max_steps=40)
    with pytest.raises(RuntimeError, match="before the first act"):
        pol.override_action({"steer": 0.0, "acceleration": 1.0, "drift": 0, "brake": 0})
    observations = random_observations(config.model, steps, seed=3)
    applied, predicted, outputs, rtgs = [], [], [], []
    for t, obs in enumerate(observations):
        rtgs.append(pol.returns_to_go)
        action = pol.act(obs)
        outputs.append(dict(pol.last_outputs))
        if 3 <= t < 7:  # perturbed steps: hard steering, full throttle
            action = {"steer": (-1.0) ** t * 0.9, "acceleration": 1.0, "drift": 0, "brake": 0}
            pol.override_action(action)
        applied.append([action[k] for k in models.ACTION_NAMES])
        predicted.append([outputs[-1]["steer"], 1.0, float(outputs[-1]["drift_logit"] > 0), 0.0])
        pol.observe(1.0)
    history = {"images": np.asarray([o["image"] for o in observations], np.uint8),
               "velocity": np.asarray([o["velocity"] for o in observations], np.float32),
               "rotation": np.asarray([o["rotation"] for o in observations], np.float32),
               "actions": np.asarray(applied, np.float32),
               "returns_to_go": np.asarray(rtgs, np.float32)}
    t = steps - 1
    start = max(0, t + 1 - context_length)
    size = min(context_length, steps)
    out = jax.tree_util.tree_map(np.asarray, forward(variables, window_batch(
        history, start, t + 1, size)))
    index = t - start
    assert_matches(outputs[t], {k: v[0, index] for k, v in out.items()}, t)
    own = dict(history, actions=np.asarray(predicted, np.float32))  # what it did before the fix
    out = jax.tree_util.tree_map(np.asarray, forward(variables, window_batch(
        own, start, t + 1, size)))
    gap = max(abs(out[k][0, index] - outputs[t][k]) for k in out)
    assert gap > 20 * TOLERANCE, gap
