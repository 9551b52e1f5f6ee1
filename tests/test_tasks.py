"""The task registry (jaxkart.tasks) and the one config upgrade point
(checkpoints.upgrade_config): every task builds, runs its loss and trains a step from
configs/default.py alone; an old config missing fields upgrades to today's defaults (or the
documented old meaning); a real checkpoint with fields removed from its config still loads and
computes what it did."""

from __future__ import annotations

import ast
import importlib
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest
from conftest import TINY_IMAGES, random_batch, tiny_config, tiny_dt_config, write_synthetic_store

from configs import default
from jaxkart import checkpoints, input_pipeline, models, tasks, training

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_MODEL = ROOT / "results" / "lighthouse" / "model"
# Modules that read the training config: after the upgrade they read every field directly.
CONFIG_READERS = ("training.py", "tasks.py", "input_pipeline.py", "models.py",
                  "checkpoints.py", "planner.py")


def _flat(config) -> dict:
    data = config if isinstance(config, dict) else checkpoints.config_to_dict(config)
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update({f"{key}.{k}": v for k, v in _flat(value).items()})
        else:
            out[key] = value
    return out


def _task_config(name: str, **model) -> ml_collections.ConfigDict:
    config = default.get_config()
    config.task = name
    config.model = tiny_config(**model)
    return config


def _frame_batch(model_config, n: int = 4, seed: int = 0) -> dict:
    """Frames [n, H, W, 3] with aim points [n, 2] and a mask whose last frame is padding."""
    rng = np.random.default_rng(seed)
    return {"images": rng.integers(0, 256, (n, *model_config.image_shape), dtype=np.uint8),
            "aim_points": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
            "mask": np.arange(n) < n - 1}


# --- the registry ------------------------------------------------------------------------------

def test_the_registry_has_every_task_and_bc_is_a_dt():
    assert tuple(tasks.TASKS) == training.TASKS == ("dt", "autoencoder", "planner")
    for name, task in tasks.TASKS.items():
        assert tasks.get(name) is task and task.name == name
    with pytest.raises(ValueError, match="task must be one of"):
        tasks.get("bc")
    bc = importlib.import_module("configs.bc").get_config("runlocal")
    assert bc.task == "dt" and not bc.model.condition_on_return  # a DT without returns
    assert [t.name for t in tasks.TASKS.values() if t.can_freeze_encoder] == ["dt"]
    assert [t.name for t in tasks.TASKS.values() if not t.takes_init] == ["autoencoder"]
    assert [t.name for t in tasks.TASKS.values() if t.flips_frames] == ["autoencoder", "planner"]


@pytest.mark.parametrize("name,steer_speed,terms", [
    ("dt", 0.0, ("steer", "acceleration", "drift")),
    ("autoencoder", 0.0, ("reconstruction",)),
    ("planner", 0.0, ("aim",)),
    ("planner", 15.0, ("aim", "steer")),
])
def test_each_task_loss_runs_on_a_tiny_batch(name, steer_speed, terms):
    config = _task_config(name)
    config.loss.planner_steer_speed = steer_speed
    task = tasks.get(name)
    variables = task.init_variables(config.model, jax.random.key(0))
    checkpoints.require_same_structure(task.expected_variables(config.model), variables, name)
    batch = random_batch(config.model, 2, 3) if name == "dt" else _frame_batch(config.model)
    batch = jax.tree.map(jnp.asarray, batch)
    model, loss_sums = task.model(config.model), task.loss_sums(config)

    @jax.jit
    def loss(variables, batch):
        return loss_sums(model.apply(variables, task.model_inputs(batch), train=False), batch)

    sums, count = loss(variables, batch)
    assert tuple(n for n, _ in task.loss_weights(config)) == terms
    assert set(sums) == set(terms)  # (jit returns the dict sorted)
    assert float(count) == float(np.sum(batch["mask"]))
    assert all(np.isfinite(float(v)) and float(v) > 0 for v in sums.values()), sums


def test_the_dt_loss_weights_follow_predict_and_loss_weights():
    config = _task_config("dt", predict=("steer", "brake"))
    config.loss.weights.brake = 0.5
    assert tasks.get("dt").loss_weights(config) == (("steer", 1.0), ("brake", 0.5))


def test_a_frozen_encoder_dt_expects_the_encoder_in_its_inference_variables():
    config = _task_config("dt", frozen_encoder=True)
    dt = tasks.get("dt")
    assert dt.frozen_encoder(config) and not tasks.get("planner").frozen_encoder(config)
    assert "encoder" in dt.expected_variables(config.model)["params"]
    assert "encoder" not in jax.eval_shape(
        lambda r: dt.init_variables(config.model, r), jax.random.key(0))["params"]


# --- every field the code reads is declared in configs/default.py -----------------------------

@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("tasks") / "store", num_episodes=3,
                                 min_steps=10, max_steps=16, image_shape=TINY_IMAGES, seed=2)


@pytest.mark.parametrize("name", list(tasks.TASKS))
def test_each_task_trains_a_step_from_the_default_config_alone(store, name):
    """Nothing falls back any more: a field the code reads that configs/default.py does not
    declare raises AttributeError here (ConfigDict has no default for a missing field)."""
    config = tiny_dt_config(store)
    config.task = name
    assert _flat(checkpoints.upgrade_config(config)) == _flat(config)  # nothing to fill in
    training.validate_config(config)
    task = training.make_task(config)
    state, encoder = training.create_train_state(config, task)
    assert encoder is None
    checkpoints.require_same_structure(checkpoints.expected_variables(config),
                                       training.inference_variables(state, encoder), name)
    splits = input_pipeline.create_splits(config)
    batch = next(input_pipeline.train_iterator(config, splits.train))
    state, metrics = training.train_step(state, batch, task)
    assert set(metrics) == ({"loss", "grad_norm", "learning_rate"}
                            | {f"loss_{n}" for n, _ in task.loss_weights})
    assert np.isfinite(float(metrics["loss"]))
    val = training.evaluate(state, task, input_pipeline.eval_batches(
        splits.val, batch_size=config.data.batch_size, max_batches=1))
    assert np.isfinite(val["loss"])


CONFIG_NAMES = ("config", "cfg", "model_config")  # what these modules call a config


def _config_chains(source: str) -> list[tuple[str, list[str], bool]]:
    """(receiver, attribute names, called) of every attribute chain read off a config in
    `source`: `config.data.batch_size` -> ("config", ["data", "batch_size"], False). Strings
    and comments are not code and are skipped."""
    chains = []
    calls = {id(n.func) for n in ast.walk(ast.parse(source)) if isinstance(n, ast.Call)}
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Attribute):
            continue
        names, base = [], node
        while isinstance(base, ast.Attribute):
            names.insert(0, base.attr)
            base = base.value
        if isinstance(base, ast.Name) and base.id == "self" and names[:1] == ["config"]:
            chains.append(("self.config", names[1:], id(node) in calls))
        elif isinstance(base, ast.Name) and base.id in CONFIG_NAMES:
            chains.append((base.id, names, id(node) in calls))
    return chains


def test_every_config_field_the_code_reads_is_declared_and_read_without_get():
    declared = set(_flat(default.get_config()))
    sections = {name.split(".")[0] for name in declared if "." in name}
    model_fields = {name.split(".")[1] for name in declared if name.startswith("model.")}
    methods = set(dir(ml_collections.ConfigDict))
    for module in CONFIG_READERS:
        source = (ROOT / "jaxkart" / module).read_text()
        for receiver, names, called in _config_chains(source):
            where = f"{module}: {receiver}.{'.'.join(names)}"
            assert not (called and names and names[-1] == "get"), f"{where}(...) falls back"
            while names and names[-1] in methods:
                names = names[:-1]
            if not names:
                continue
            field = ".".join(names)
            if receiver == "config" and names[0] in sections:
                # a section, or a field of one (loss.weights, model.fixed_actions: dicts)
                known = any(d == field or d.startswith(f"{field}.") for d in declared)
            elif receiver == "config" and module not in ("models.py", "planner.py"):
                known = field in declared
            else:  # a model config
                known = names[0] in model_fields
            assert known, f"{where} is read, and configs/default.py does not declare it"


@pytest.mark.parametrize("module", ["default", "paper", "autoencoder", "planner", "nodrift",
                                    "drift", "full", "bc"])
def test_preset_configs_declare_no_field_the_default_lacks(module):
    for arg in (None, "runlocal"):
        config = importlib.import_module(f"configs.{module}").get_config(arg)
        assert set(_flat(config)) == set(_flat(default.get_config())), (module, arg)
        assert _flat(checkpoints.upgrade_config(config)) == _flat(config)


# --- the upgrade ---------------------------------------------------------------------------------

def test_an_old_config_missing_fields_upgrades_to_the_default_for_them():
    defaults = _flat(default.get_config())
    full = checkpoints.config_to_dict(default.get_config())
    full["model"]["context_length"] = 60  # fields it has stay as they are
    full["loss"]["an_unknown_field"] = 3  # unknown ones too
    for field in defaults:  # every field, deleted alone
        old = json.loads(json.dumps(full))
        *parents, leaf = field.split(".")
        holder = old
        for parent in parents:
            holder = holder[parent]
        del holder[leaf]
        upgraded = _flat(checkpoints.upgrade_config(old))
        want = checkpoints.OLD_MEANINGS.get(field, defaults[field])
        assert upgraded == {**_flat(full), field: want}, field
    # Whole sections and several fields at once, as the oldest configs lack them.
    old = json.loads(json.dumps(full))
    for section, field in (("data", "action_labels"), ("data", "upweight"),
                           ("model", "hidden_action_inputs"), ("model", "condition_on_return"),
                           ("model", "conv_impl"), ("model", "attention_block")):
        del old[section][field]
    del old["loss"], old["task"]
    upgraded = checkpoints.upgrade_config(old)
    assert upgraded.task == "dt" and upgraded.loss.planner_steer_speed == 0.0
    assert upgraded.loss.weights.to_dict() == default.get_config().loss.weights.to_dict()
    assert upgraded.data.action_labels == "executed" and upgraded.data.upweight == 1
    assert upgraded.model.hidden_action_inputs == () and upgraded.model.condition_on_return
    # The fields whose absence meant something else: what the code did before they existed.
    assert upgraded.model.conv_impl == "xla" and upgraded.model.attention_block == 0
    assert isinstance(upgraded.model.image_shape, tuple)
    again = checkpoints.upgrade_config(upgraded)
    assert _flat(again) == _flat(upgraded)  # idempotent


def test_a_workdir_of_an_old_config_resumes_with_todays_config(tmp_path):
    config = checkpoints.upgrade_config(default.get_config())
    workdir = tmp_path / "run"
    (workdir / checkpoints.LATEST_DIR / "1").mkdir(parents=True)  # something trained
    old = checkpoints.config_to_dict(config)
    del old["loss"]["planner_steer_speed"], old["data"]["action_labels"]
    (workdir / checkpoints.CONFIG_FILE).write_text(json.dumps(old))
    assert checkpoints.check_workdir(workdir, config) is True  # absent meant the default
    config.data.action_labels = "expert"
    with pytest.raises(checkpoints.CheckpointError, match="data.action_labels: 'executed'"):
        checkpoints.check_workdir(workdir, config)


@pytest.mark.skipif(not SHIPPED_MODEL.is_dir(), reason="no shipped model")
def test_a_real_checkpoint_with_fields_missing_from_its_config_loads_and_computes_the_same(
        tmp_path):
    """The shipped DT (frozen encoder, K=60), its stored config stripped of every field added
    since the first checkpoints: it loads, upgraded, and its forward pass is unchanged."""
    config, variables = checkpoints.load_for_inference(SHIPPED_MODEL, "best")
    assert _flat(config) == _flat(checkpoints.upgrade_config(config))
    copy = tmp_path / "model"
    shutil.copytree(SHIPPED_MODEL, copy)
    (step_dir,) = (copy / checkpoints.BEST_DIR).iterdir()
    stored = json.loads((step_dir / "config" / "metadata").read_text())
    for field in ("conv_impl", "attention_block", "hidden_action_inputs", "condition_on_return"):
        del stored["model"][field]
    for field in ("top_fraction", "upweight", "upweight_fraction", "action_labels"):
        del stored["data"][field]
    stored["loss"].pop("planner_steer_speed", None)
    (step_dir / "config" / "metadata").write_text(json.dumps(stored))
    checkpoints.write_files_manifest(step_dir)  # the edit is not damage

    old_config, old_variables = checkpoints.load_for_inference(copy, "best")
    assert old_config.model.conv_impl == "xla" and old_config.model.attention_block == 0
    changed = {k for k, v in _flat(old_config).items() if _flat(config).get(k) != v}
    # The two old meanings, and the deleted data fields the shipped model had set otherwise
    # than the default (they come back as the default: the data is not the model's concern).
    defaults = _flat(default.get_config())
    expected = {"model.conv_impl", "model.attention_block"} | {
        f"data.{f}" for f in ("top_fraction", "upweight", "upweight_fraction", "action_labels")
        if _flat(config)[f"data.{f}"] != defaults[f"data.{f}"]}
    assert changed == expected
    jax.tree.map(np.testing.assert_array_equal, old_variables, variables)
    batch = random_batch(config.model.copy_and_resolve_references(), 1, 5)
    batch["images"] = np.random.default_rng(1).integers(
        0, 256, (1, 5, *config.model.image_shape), dtype=np.uint8)
    batch.pop("image_embeddings", None)
    now = models.DecisionTransformer(config.model).apply(variables, batch, train=False)
    before = models.DecisionTransformer(old_config.model).apply(variables, batch, train=False)
    for key in now:  # xla convolutions and einsum attention: equal up to float rounding
        np.testing.assert_allclose(before[key], now[key], rtol=1e-4, atol=1e-5, err_msg=key)


def test_dt_loss_weights_make_a_weighted_mean_over_the_steps():
    rng = np.random.default_rng(0)
    outputs = {name: jnp.asarray(rng.normal(size=(2, 3)), jnp.float32)
               for name in ("steer", "acceleration", "drift_logit", "brake_logit")}
    batch = {"actions": jnp.asarray(rng.uniform(0, 1, (2, 3, 4)).round(), jnp.float32),
             "mask": jnp.asarray([[True, True, False], [True, True, True]])}
    predict = ("steer", "drift")
    plain, count = tasks.dt_loss_sums(outputs, batch, predict)
    ones, ones_count = tasks.dt_loss_sums(outputs, {**batch, "loss_weights": jnp.ones((2, 3))},
                                          predict)
    assert float(count) == float(ones_count) == 5.0
    assert all(np.isclose(float(plain[k]), float(ones[k])) for k in predict)
    # Only step (1, 2) counts: the weighted mean is that step's loss, whatever its weight.
    only = jnp.zeros((2, 3)).at[1, 2].set(3.0)
    sums, weight = tasks.dt_loss_sums(outputs, {**batch, "loss_weights": only}, predict)
    steer = (float(outputs["steer"][1, 2]) - float(batch["actions"][1, 2, 0])) ** 2
    assert float(weight) == 3.0 and np.isclose(float(sums["steer"]) / 3.0, steer, rtol=1e-5)
    # The drift loss's own weights (data.drift_onset_weight): the drift term only, the count
    # unchanged.
    drift_weights = jnp.asarray([[2.0, 0.0, 7.0], [1.0, 0.0, 0.0]])
    weighted, weighted_count = tasks.dt_loss_sums(
        outputs, {**batch, "drift_weights": drift_weights}, predict)
    bce = np.asarray(optax.sigmoid_binary_cross_entropy(outputs["drift_logit"],
                                                        batch["actions"][..., 2]))
    assert float(weighted_count) == 5.0 and float(weighted["steer"]) == float(plain["steer"])
    assert np.isclose(float(weighted["drift"]), 2 * bce[0, 0] + bce[1, 0], rtol=1e-5)
    # A weight under the mask adds nothing.
    masked = jnp.zeros((2, 3)).at[0, 2].set(5.0).at[0, 0].set(1.0)
    sums, weight = tasks.dt_loss_sums(outputs, {**batch, "loss_weights": masked}, predict)
    assert float(weight) == 1.0


def test_an_acceleration_threshold_needs_a_predicted_acceleration_below_one(store):
    config = tiny_dt_config(store)
    config.model.acceleration_threshold = 0.5
    training.validate_config(config)
    for threshold, predict in ((1.0, ("steer", "acceleration")), (-0.5, ("steer", "acceleration")),
                               (0.5, ("steer", "drift"))):
        config.model.acceleration_threshold, config.model.predict = threshold, predict
        with pytest.raises(training.ConfigError, match="acceleration_threshold must be in"):
            training.validate_config(config)
