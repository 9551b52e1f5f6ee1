"""Tests of jaxkart.bench.torch_reference, the PyTorch reference of the train-step benchmark.

torch and transformers (the `torch` extra) must be installed: CI installs it, so a missing one
fails every test here with the reason, never a silent skip.
"""

from __future__ import annotations

import json
import math

import jax
import pytest

from configs import default, full
from jaxkart import models
from jaxkart.bench import torch_reference

_MISSING = torch_reference.available()

# Paper sizes: HF's GPT-2 wte (1 x 128) + wpe (6144 x 128), predict_state (128 -> 384) and
# predict_return (128 -> 1), which jaxkart's Flax DT does not have.
HF_EXTRA_PARAMS = 128 + 6144 * 128 + (128 * 384 + 384) + (128 + 1)


@pytest.fixture(autouse=True)
def _require_torch():
    if _MISSING is not None:
        pytest.fail(f"the torch extra is required for these tests: {_MISSING}", pytrace=False)


def flax_param_count(frozen: bool, size: str = "paper") -> int:
    """Parameters of jaxkart's DT at configs/full.py's sizes, or at configs/default.py's
    tiny_model's with 96x128 images for "tiny" (shapes only, nothing compiled)."""
    cfg = full.get_config().model
    if size == "tiny":
        default.tiny_model(cfg)
        cfg.image_shape = (96, 128, 3)
    cfg.frozen_encoder = frozen
    variables = jax.eval_shape(lambda rng: models.init_variables(cfg, rng), jax.random.PRNGKey(0))
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(variables["params"]))


@pytest.mark.parametrize("frozen", [True, False], ids=["frozen", "trained"])
def test_tiny_run_returns_a_complete_result(frozen):
    result = torch_reference.bench_torch_train(frozen, batch=1, time=8, repeats=2, warmup=1,
                                           threads=1)
    expected_keys = {"framework", "torch_version", "transformers_version", "encoder", "batch",
                     "time", "threads", "step_s_median", "step_s_all", "timesteps_per_s",
                     "params", "loss"}
    assert expected_keys <= set(result)
    assert result["framework"] == "pytorch"
    assert result["encoder"] == ("frozen (cached embeddings)" if frozen else "trained end to end")
    assert (result["batch"], result["time"], result["threads"]) == (1, 8, 1)
    assert result["torch_version"] and result["transformers_version"]
    assert len(result["step_s_all"]) == 2
    for value in [*result["step_s_all"], result["step_s_median"], result["timesteps_per_s"],
                  result["params"], result["loss"]]:
        assert math.isfinite(value) and value > 0
    assert result["timesteps_per_s"] == pytest.approx(8 / result["step_s_median"], rel=1e-2)


@pytest.mark.parametrize("frozen", [True, False], ids=["frozen", "trained"])
def test_param_count_is_jaxkarts_plus_hf_extras(frozen):
    model = torch_reference.TorchDT(frozen)
    torch_count = torch_reference.trainable_params(model)
    assert torch_reference.hf_extra_params() == HF_EXTRA_PARAMS == 836_225
    assert torch_count - flax_param_count(frozen) == HF_EXTRA_PARAMS
    # ... and the extras are exactly those four modules.
    dt = model.dt
    extras = sum(torch_reference.trainable_params(m) for m in
                 (dt.encoder.wte, dt.encoder.wpe, dt.predict_state, dt.predict_return))
    assert extras == HF_EXTRA_PARAMS
    assert (model.encoder is None) == frozen


@pytest.mark.parametrize("frozen", [True, False], ids=["frozen", "trained"])
def test_tiny_size_matches_jaxkarts_tiny_model(frozen):
    model = torch_reference.TorchDT(frozen, size="tiny")
    hidden, state_dim = 32, 3 * 16
    extra = hidden + 6144 * hidden + (hidden * state_dim + state_dim) + (hidden + 1)
    assert torch_reference.hf_extra_params("tiny") == extra
    assert torch_reference.trainable_params(model) - flax_param_count(frozen, "tiny") == extra
    result = torch_reference.bench_torch_train(frozen, batch=1, time=4, repeats=1, warmup=0,
                                           threads=1, size="tiny")
    assert result["size"] == "tiny" and math.isfinite(result["loss"])
    assert result["onednn"] is False  # its backward aborted in oneDNN on an AMD EPYC host


@pytest.mark.parametrize("frozen", [True, False], ids=["frozen", "trained"])
def test_train_step_decreases_the_loss_on_a_fixed_batch(frozen):
    torch_reference.torch.set_num_threads(1)
    model, _, step = torch_reference.make_trainer(frozen, seed=0)
    assert model.training  # dropout and batch statistics on, as in real training
    batch = torch_reference.random_batch(frozen, batch=1, time=8, seed=0)
    before = None if frozen else model.encoder.stem[0].weight.detach().clone()
    losses = [step(batch) for _ in range(20)]
    assert all(math.isfinite(loss) for loss in losses)
    first, last = sum(losses[:3]) / 3, sum(losses[-3:]) / 3
    assert last < 0.85 * first, losses
    if not frozen:  # the CNN trains end to end
        assert not torch_reference.torch.equal(before, model.encoder.stem[0].weight)


def test_cli_prints_json(capsys):
    torch_reference.main(["--frozen", "--batch", "1", "--time", "4", "--repeats", "1", "--warmup",
                      "0", "--threads", "1"])
    result = json.loads(capsys.readouterr().out)
    assert result["encoder"] == "frozen (cached embeddings)" and result["time"] == 4
