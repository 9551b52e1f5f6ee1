"""Shipping a model: parameters only, loadable as a workdir, replaced only as a whole."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxkart import checkpoints, export


def test_export_is_the_best_checkpoint_and_loads(dt_workdir, tmp_path):
    out = tmp_path / "model"
    info = export.export(dt_workdir, out, name="tiny", extra={"note": "test"})
    assert info["name"] == "tiny" and info["task"] == "dt" and info["note"] == "test"
    assert json.loads((out / "model.json").read_text()) == info
    assert (out / "config.json").read_text() == (dt_workdir / "config.json").read_text()
    assert not (out / "checkpoints").exists(), "no optimizer or data-loader state ships"
    config, variables = checkpoints.load_for_inference(out, "best")
    _, original = checkpoints.load_for_inference(dt_workdir, "best")
    for a, b in zip(jax.tree.leaves(variables), jax.tree.leaves(original), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A second export replaces the first as a whole.
    (out / "stray.txt").write_text("x")
    export.export(dt_workdir, out)
    assert not (out / "stray.txt").exists() and (out / "model.json").exists()


def test_export_refusals(dt_workdir, tmp_path):
    with pytest.raises(export.ExportError, match="no finished best checkpoint"):
        export.export(tmp_path / "nothing", tmp_path / "m")
    with pytest.raises(export.ExportError, match="MB"):
        export.export(dt_workdir, tmp_path / "m", max_bytes=10)
    assert not (tmp_path / "m").exists()
    assert export.main([str(tmp_path / "nothing"), str(tmp_path / "m")]) == 1
