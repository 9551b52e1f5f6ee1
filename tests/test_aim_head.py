"""The DT's aim head (model.aim_head): the exact aim point as an auxiliary target, its loss and
data, the policy's prediction of it, and drift onsets by the coach's rule on it."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxkart import (
    actors,
    controllers,
    input_pipeline,
    models,
    policy,
    tasks,
    training,
)
from jaxkart.evaluation import checks, protocol
from tests.conftest import (
    TINY_IMAGES,
    random_batch,
    save_best_checkpoint,
    tiny_config,
    tiny_dt_config,
    write_synthetic_store,
)
from tests.test_policy import (
    assert_matches,
    experiment_config,
    random_observations,
    run_episode,
    window_batch,
)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("aim") / "store", num_episodes=3,
                                 min_steps=10, max_steps=16, image_shape=TINY_IMAGES, seed=4)


def test_the_aim_head_is_one_more_output_and_changes_no_action_output():
    plain, aimed = tiny_config(), tiny_config(aim_head=True)
    batch = random_batch(plain, 2, 5)
    v_plain = models.init_variables(plain, jax.random.key(0))
    v_aimed = models.init_variables(aimed, jax.random.key(0))
    assert "aim_head" in v_aimed["params"] and "aim_head" not in v_plain["params"]
    # The same weights elsewhere: the action outputs are the plain model's.
    shared = {**v_aimed, "params": {k: v for k, v in v_aimed["params"].items() if k != "aim_head"}}
    out_plain = models.DecisionTransformer(plain).apply(shared, batch, train=False)
    out_aimed = models.DecisionTransformer(aimed).apply(v_aimed, batch, train=False)
    assert out_aimed["aim"].shape == (2, 5, 2) and "aim" not in out_plain
    assert np.all(np.abs(np.asarray(out_aimed["aim"])) < 1)
    for name, value in out_plain.items():
        np.testing.assert_allclose(np.asarray(out_aimed[name]), np.asarray(value), atol=1e-6)


def test_the_aim_loss_is_the_squared_aim_error_under_the_mask():
    config = tiny_dt_config("unused")
    config.model.predict = ("steer",)
    config.model.aim_head = True
    config.loss.weights.aim = 0.5
    task = tasks.get("dt")
    assert task.loss_weights(config) == (("steer", 1.0), ("aim", 0.5))
    rng = np.random.default_rng(0)
    aim = rng.uniform(-1, 1, (2, 4, 2)).astype(np.float32)
    target = rng.uniform(-1, 1, (2, 4, 2)).astype(np.float32)
    mask = np.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool)
    outputs = {"steer": jnp.zeros((2, 4)), "aim": jnp.asarray(aim)}
    batch = {"actions": jnp.zeros((2, 4, 4)), "mask": jnp.asarray(mask),
             "aim_points": jnp.asarray(np.where(mask[..., None], target, np.inf))}
    sums, count = task.loss_sums(config)(outputs, batch)
    expected = np.sum(np.mean((aim - target) ** 2, -1)[mask])
    np.testing.assert_allclose(float(sums["aim"]), expected, rtol=1e-5)  # inf under the mask
    assert float(count) == mask.sum()
    config.model.aim_head = False
    assert [n for n, _ in task.loss_weights(config)] == ["steer"]


def test_sequences_carry_each_steps_aim_point_only_with_the_aim_head(store):
    config = tiny_dt_config(store)
    config.model.aim_head = True
    train, val = input_pipeline.episode_splits(config)
    splits = input_pipeline.sequence_splits(config, train, val)
    example = splits.train[0]
    index, start, stop = splits.train.windows[0]
    episode = splits.train.episode(index)
    n = stop - start
    np.testing.assert_array_equal(example["aim_points"][:n],
                                  np.asarray(episode.array("aim_points")[start:stop]))
    assert not example["aim_points"][n:].any()
    config.model.aim_head = False
    assert "aim_points" not in input_pipeline.sequence_splits(config, train, val).train[0]


@pytest.mark.parametrize("context_length", [64, 6])
def test_the_policy_reports_the_aim_point_the_forward_pass_predicts(context_length):
    config = experiment_config(context_length=context_length, aim_head=True)
    variables = models.init_variables(config.model, jax.random.key(1))
    forward = jax.jit(functools.partial(models.DecisionTransformer(config.model).apply,
                                        train=False))
    steps = 10
    pol = policy.make_policy_fn(config, variables, target_return=30.0, max_steps=40)
    history = run_episode(pol, random_observations(config.model, steps, seed=2), seed=2)
    assert history["outputs"]["aim"].shape == (steps, 2)
    for t in (0, steps - 1):
        start = 0 if pol.window is None else max(0, t + 1 - pol.window)
        size = steps if pol.window is None else pol.window
        out = forward(variables, window_batch(history, start, t + 1, size))
        assert_matches({"aim": history["outputs"]["aim"][t]},
                       {"aim": np.asarray(out["aim"])[0, t - start]}, t)


class _FakePolicy:
    """A policy whose aim point and drift output are given per step."""

    def __init__(self, aims, drifts):
        self.aims, self.drifts, self.t, self.overridden = list(aims), list(drifts), 0, []

    def reset(self, target_return=None, seed=None):
        self.t = 0

    def act(self, obs):
        self.last_outputs = {"aim": [self.aims[self.t], 0.0]}
        action = {"steer": 0.1, "acceleration": 1.0, "drift": self.drifts[self.t], "brake": 0}
        self.t += 1
        return action

    def override_action(self, action):
        self.overridden.append((self.t - 1, action["drift"]))

    def observe(self, reward):
        pass


def _drifts(actor, speeds):
    """The executed drift of an episode at these speeds (one step each)."""
    actor.reset(0)
    out = []
    for speed in speeds:
        action = actor.act({"velocity": np.array([speed, 0.0, 0.0])}, {})
        actor.observe(action, 0.0)
        out.append(action["drift"])
    return out


def test_drift_from_the_aim_is_the_coachs_rule_and_the_context_holds_it():
    aims = [0.0, 0.3, 0.3, 0.17, 0.17, 0.0]
    speeds = [10.0, 10.0, 10.0, 10.0, 20.0, 20.0]
    fake = _FakePolicy(aims, drifts=[1, 0, 0, 0, 0, 0])
    actor = actors.PolicyActor(fake, drift_from="aim")
    executed = _drifts(actor, speeds)
    expected = [int(controllers.coach_drifts(a, s)) for a, s in zip(aims, speeds, strict=True)]
    assert executed == expected == [0, 1, 1, 0, 1, 0]
    # the context holds the executed drift wherever it is not the DT's own output
    assert fake.overridden == [(0, 0), (1, 1), (2, 1), (4, 1)]
    assert actor.describe()["drift_from"] == "aim"
    # with the macro, the onset at step 1 is held for 3 steps, then none for 2
    fake = _FakePolicy(aims, drifts=[0] * 6)
    actor = actors.PolicyActor(fake, drift_from="aim", hold=(3, 2))
    held = _drifts(actor, speeds)
    assert held == [0, 1, 1, 1, 0, 0]
    # a DT without an aim head: one clear error
    fake = _FakePolicy(aims, drifts=[0] * 6)
    fake.act = lambda obs: (setattr(fake, "last_outputs", {"steer": 0.0}) or
                            {"steer": 0.0, "acceleration": 1.0, "drift": 0, "brake": 0})
    with pytest.raises(ValueError, match="aim head"):
        actors.PolicyActor(fake, drift_from="aim").act({"velocity": np.zeros(3)}, {})
    # the exact aim point instead (the diagnostic): the info's, whatever the DT predicts
    fake = _FakePolicy(aims, drifts=[0] * 6)
    actor = actors.PolicyActor(fake, drift_from="exact_aim")
    actor.reset(0)
    exact = [actor.act({"velocity": np.array([20.0, 0, 0])}, {"aim": (x, 0.0)})["drift"]
             for x in (0.0, -0.3, 0.1)]
    assert exact == [0, 1, 0]


def test_the_protocol_takes_drift_from_aim_for_a_dt_with_an_aim_head_only(store, tmp_path):
    spec = protocol.parse_controller("dt:runs/x#target=360#drift_from_aim=1#hold=16#cooldown=6")
    assert spec.drift_from == "aim" and spec.name == ("dt:x#target=360#drift_from_aim=1#hold=16"
                                                      "#cooldown=6")
    assert spec.describe()["drift_from"] == "aim"
    assert not protocol.parse_controller("dt:runs/x#drift_from_aim=0").drift_from
    assert protocol.parse_controller("dt:runs/x#drift_from_exact_aim=1").drift_from == "exact_aim"
    with pytest.raises(protocol.EvaluationError, match="drift_from_aim is 1"):
        protocol.parse_controller("dt:runs/x#drift_from_aim=2")
    with pytest.raises(protocol.EvaluationError, match="not both"):
        protocol.parse_controller("dt:runs/x#drift_from_aim=1#drift_from_exact_aim=1")
    # a workdir whose model has no aim head is refused before anything plays
    config = tiny_dt_config(store)
    save_best_checkpoint(tmp_path / "plain", training.init_variables(config, jax.random.PRNGKey(0)),
                         config)
    rules = protocol.Protocol(track="lighthouse", max_steps=32)
    with pytest.raises(protocol.EvaluationError, match="needs a DT with an aim head"):
        checks.check_dt(protocol.parse_controller(f"dt:{tmp_path / 'plain'}#drift_from_aim=1"),
                        rules)
    checks.check_dt(protocol.parse_controller(f"dt:{tmp_path / 'plain'}"), rules)  # without: fine
