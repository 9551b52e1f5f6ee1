"""python -m jaxkart.return_sensitivity: a DT's drift logits on a store's laps, open loop,
under several target returns."""

from __future__ import annotations

import subprocess
import sys

import jax
import numpy as np
import pytest

from jaxkart import checkpoints, policy, return_sensitivity


@pytest.fixture(scope="module")
def trained(dt_workdir):
    return checkpoints.load_for_inference(dt_workdir, "best")


def _rows(config, variables, store, offsets=(-20.0, 0.0, 40.0)):
    pol = policy.make_policy_fn(config, variables, target_return=0.0, max_steps=16)
    return return_sensitivity.lap_rows(store, pol, list(offsets), (0.0, 1e9))


def test_a_dt_that_cannot_see_the_return_moves_no_logit(dt_workdir, trained):
    config, variables = trained
    store = dt_workdir.parent / "store"
    blind = jax.tree_util.tree_map(lambda x: x, variables)
    blind["params"]["rtg_embed"]["kernel"] = np.zeros_like(variables["params"]["rtg_embed"]["kernel"])
    rows = _rows(config, blind, store)
    assert len(rows) == 3
    for r in rows:  # every step replayed (the stretch covers the lap), the same under every offset
        assert r["logits"].shape == (3, r["steps"])
        np.testing.assert_array_equal(r["logits"][0], r["logits"][2])
    s = return_sensitivity.summary(rows, [-20.0, 0.0, 40.0])
    assert s["median_move_per_10"] == 0 and s["decisions_changed"] == 0


def test_a_dt_that_sees_the_return_moves_its_logits_and_the_table_says_so(dt_workdir, trained):
    config, variables = trained
    store = dt_workdir.parent / "store"
    loud = jax.tree_util.tree_map(lambda x: x, variables)
    loud["params"]["rtg_embed"]["kernel"] = np.asarray(variables["params"]["rtg_embed"]["kernel"]) * 50
    rows = _rows(config, loud, store)
    s = return_sensitivity.summary(rows, [-20.0, 0.0, 40.0])
    assert s["median_move_per_10"] > 0
    # offset 0 replays the lap at its own return: the logits of a fresh policy at that target
    pol = policy.make_policy_fn(config, loud, target_return=0.0, max_steps=16)
    first = rows[0]
    again = return_sensitivity.replay_logits(pol, store / first["episode"], first["target"],
                                             first["steps"])
    np.testing.assert_allclose(again, first["logits"][1], rtol=1e-5, atol=1e-5)
    table = return_sensitivity.markdown(rows, [-20.0, 0.0, 40.0], (0.0, 1e9))
    assert table.count("| episode_") == 3 and "per 10 of return" in table


def test_the_command_refuses_a_path_that_is_no_store_in_one_line(tmp_path, dt_workdir):
    run = subprocess.run([sys.executable, "-m", "jaxkart.return_sensitivity", str(tmp_path),
                          str(dt_workdir)], capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and "no finished episodes" in run.stderr
    run = subprocess.run([sys.executable, "-m", "jaxkart.return_sensitivity", str(tmp_path),
                          str(dt_workdir), "--stretch", "9"], capture_output=True, text=True)
    assert run.returncode == 2 and "--stretch START:END" in run.stderr
