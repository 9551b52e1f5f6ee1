"""python -m jaxkart.heading_sensitivity: a DT's steer on stores' laps, open loop, with the
track turned about the vertical."""

from __future__ import annotations

import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from jaxkart import checkpoints, heading_sensitivity, models, policy


@pytest.fixture(scope="module")
def trained(dt_workdir):
    return checkpoints.load_for_inference(dt_workdir, "best")


def test_turning_keeps_the_kart_frame_state_and_changes_the_world_one():
    rng = np.random.default_rng(0)
    velocity = rng.normal(0, 10, (7, 3)).astype(np.float32)
    rotation = rng.normal(size=(7, 4)).astype(np.float32)
    rotation /= np.linalg.norm(rotation, axis=1, keepdims=True)
    same = heading_sensitivity.turned(velocity, rotation, 0)
    assert same[0] is velocity and same[1] is rotation
    v, q = heading_sensitivity.turned(velocity, rotation, 90)
    np.testing.assert_allclose(v[:, 1], velocity[:, 1], atol=1e-5)  # the vertical stays
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), np.linalg.norm(velocity, axis=1),
                               rtol=1e-5)
    assert not np.allclose(v, velocity, atol=1e-2)
    for a, b in zip(models.kart_frame_state(jnp.asarray(v), jnp.asarray(q)),
                    models.kart_frame_state(jnp.asarray(velocity), jnp.asarray(rotation)),
                    strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4)


def test_a_kart_frame_dt_steers_alike_at_every_angle_and_a_world_frame_one_does_not(
        dt_workdir, trained):
    config, variables = trained
    store = dt_workdir.parent / "store"
    angles = [0.0, 90.0, 180.0]
    world = heading_sensitivity.store_rows(
        policy.make_policy_fn(config, variables, target_return=0.0, max_steps=16), [store],
        angles, laps=2)
    assert world[0]["laps"] == 2
    assert world[0]["error"][90.0] != world[0]["error"][0.0]
    kart_config = config.copy_and_resolve_references()
    kart_config.model.state_frame = "kart"
    kart = heading_sensitivity.store_rows(
        policy.make_policy_fn(kart_config, variables, target_return=0.0, max_steps=16), [store],
        angles, laps=2)
    for a in angles[1:]:
        assert kart[0]["error"][a] == pytest.approx(kart[0]["error"][0.0], abs=1e-5)
    assert kart[0]["zero"] == world[0]["zero"] > 0
    table = heading_sensitivity.markdown(world + kart, angles)
    assert table.count("| ") > 10 and "| mean |" in table and "90 deg" in table


def test_the_command_prints_its_table_and_refuses_a_path_that_is_no_store(tmp_path, dt_workdir):
    store = dt_workdir.parent / "store"
    run = subprocess.run([sys.executable, "-m", "jaxkart.heading_sensitivity", str(dt_workdir),
                          str(store), "--angles", "0,45", "--laps", "1"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "45 deg" in run.stdout and "| mean |" in run.stdout
    bad = subprocess.run([sys.executable, "-m", "jaxkart.heading_sensitivity", str(dt_workdir),
                          str(tmp_path)], capture_output=True, text=True)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        f"error: {tmp_path} holds no finished episodes (not an episode store?); pass a store "
        f"collect.py wrote"]
