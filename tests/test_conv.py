"""Tests of jaxkart.conv: the fast convolutions equal flax's nn.Conv / nn.ConvTranspose.

Every shape the paper's encoder and decoder use (and odd ones), forward outputs and gradients
with respect to the input and the kernel, against flax's modules with the same parameters;
parameter trees identical to flax's; the whole Encoder, AutoEncoder and a tiny Decision
Transformer with conv_impl "xla" vs "fast" from the same variables.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import default
from jaxkart import checkpoints, conv, models

RTOL = ATOL = 1e-5  # float32: the implementations differ only in summation order


def assert_trees_close(actual, expected, rtol=RTOL, atol=ATOL, scaled=False):
    """Leafwise assert_allclose; scaled: atol relative to each leaf's largest |value| (>= 1).

    Whole models need `scaled`: rounding differences of 1e-7 relative, amplified by the
    BatchNorms, reach 1e-5 absolute in gradients of magnitude 10.
    """
    assert jax.tree_util.tree_structure(actual) == jax.tree_util.tree_structure(expected)

    def check(path, a, e):
        a, e = np.asarray(a), np.asarray(e)
        tol = atol * max(1.0, float(np.max(np.abs(e)))) if scaled and e.size else atol
        np.testing.assert_allclose(a, e, rtol=rtol, atol=tol, err_msg=jax.tree_util.keystr(path))

    jax.tree_util.tree_map_with_path(check, actual, expected)


def random(shape, seed, scale=1.0):
    return jnp.asarray(np.random.default_rng(seed).normal(0, scale, shape).astype(np.float32))


# (input shape [N, H, W, C], features, kernel, stride, padding): the encoder's convs at the
# paper's sizes (stem, blocks 0-2), their odd-sized cousins, and VALID / explicit paddings.
CONV_CASES = [
    ((2, 96, 128, 3), 16, 7, 4, ((3, 3), (3, 3))),  # stem
    ((2, 30, 41, 3), 16, 7, 4, ((3, 3), (3, 3))),  # stem, odd size
    ((2, 24, 32, 16), 32, 3, 1, "SAME"),  # block0 conv0
    ((2, 24, 32, 32), 32, 3, 2, "SAME"),  # block0 conv1
    ((2, 24, 32, 16), 32, 1, 2, "SAME"),  # block0 shortcut
    ((2, 12, 16, 32), 64, 3, 1, "SAME"),  # block1 conv0 (and block0 conv2's 12x16 maps)
    ((2, 12, 16, 64), 64, 3, 2, "SAME"),  # block1 conv1
    ((2, 6, 8, 64), 128, 3, 1, "SAME"),  # block2 conv0
    ((2, 6, 8, 128), 128, 3, 2, "SAME"),  # block2 conv1 -> 3x4
    ((2, 3, 4, 128), 128, 3, 1, "SAME"),  # block2 conv2 on 3x4
    ((2, 6, 8, 64), 128, 1, 2, "SAME"),  # block2 shortcut
    ((3, 3, 4, 8), 8, 3, 2, "SAME"),  # 3x4 -> 2x2 (odd: padding on both sides)
    ((3, 7, 5, 4), 6, 3, 2, "SAME"),
    ((3, 3, 4, 5), 4, 1, 2, "SAME"),
    ((2, 9, 9, 3), 4, 3, 2, "VALID"),
    ((2, 10, 11, 3), 5, 3, 1, ((0, 2), (1, 0))),
]

# The decoder's transposed convs (flax's ConvTranspose, "SAME", transpose_kernel=False).
TRANSPOSE_CASES = [
    ((2, 3, 4, 128), 64, 3, 1, "SAME"),  # block0 conv0 on 3x4
    ((2, 3, 4, 64), 64, 3, 2, "SAME"),  # block0 conv1: 3x4 -> 6x8
    ((2, 3, 4, 128), 64, 1, 2, "SAME"),  # block0 shortcut
    ((2, 6, 8, 32), 32, 3, 2, "SAME"),  # block1 conv1
    ((2, 12, 16, 16), 16, 3, 2, "SAME"),  # block2 conv1 -> 24x32
    ((2, 12, 16, 32), 16, 1, 2, "SAME"),  # block2 shortcut
    ((2, 24, 32, 16), 3, 7, 4, "SAME"),  # head: 24x32 -> 96x128, 3 channels
    ((2, 24, 32, 16), 1, 7, 4, "SAME"),  # head, grayscale
    ((3, 5, 3, 4), 6, 3, 2, "SAME"),  # odd sizes
    ((3, 5, 3, 4), 6, 3, 2, "VALID"),
]


def _case_id(case):
    shape, features, k, s, padding = case
    return f"{'x'.join(map(str, shape))}-{features}-k{k}s{s}-{padding}"


class _Wrap(nn.Module):
    """One conv under the same name, so flax's and jaxkart's draw the same initial values."""

    make: callable

    @nn.compact
    def __call__(self, x):
        return self.make(name="conv")(x)


def _modules(transpose: bool, features, k, s, padding, use_bias):
    kwargs = dict(features=features, kernel_size=(k, k), strides=(s, s), padding=padding,
                  use_bias=use_bias)
    flax_cls = nn.ConvTranspose if transpose else nn.Conv
    ours = conv.ConvTranspose2D if transpose else conv.Conv2D
    return {"flax": _Wrap(functools.partial(flax_cls, **kwargs)),
            **{impl: _Wrap(functools.partial(ours, impl=impl, **kwargs)) for impl in conv.IMPLS}}


def _check_against_flax(transpose, case, use_bias):
    shape, features, k, s, padding = case
    modules = _modules(transpose, features, k, s, padding, use_bias)
    x = random(shape, 0)
    variables = modules["flax"].init(jax.random.key(1), x)
    variables = jax.tree_util.tree_map(lambda v: v + random(v.shape, 2, 0.1), variables)  # bias != 0
    results = {}
    for name, module in modules.items():
        # Parameters: the same tree, shapes and initial values as flax's.
        assert_trees_close(module.init(jax.random.key(1), x), modules["flax"].init(
            jax.random.key(1), x), rtol=0, atol=0)
        y, vjp = jax.vjp(lambda v, x, m=module: m.apply(v, x), variables, x)
        # Cotangent scaled so that kernel gradients (sums over N*H*W) are O(1).
        ct = random(y.shape, 3, 1 / np.sqrt(np.prod(y.shape[:3])))
        results[name] = (y, *vjp(ct))
    for impl in conv.IMPLS:
        y, dvars, dx = results[impl]
        np.testing.assert_allclose(y, results["flax"][0], rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(dx, results["flax"][2], rtol=RTOL, atol=ATOL)
        assert_trees_close(dvars, results["flax"][1])


@pytest.mark.parametrize("case", CONV_CASES, ids=_case_id)
def test_conv_equals_flax(case):
    _check_against_flax(False, case, use_bias=False)


@pytest.mark.parametrize("case", TRANSPOSE_CASES, ids=_case_id)
def test_conv_transpose_equals_flax(case):
    _check_against_flax(True, case, use_bias=True)


@pytest.mark.parametrize("transpose", [False, True])
def test_bias(transpose):
    _check_against_flax(transpose, ((2, 6, 8, 16), 32, 3, 2, "SAME"), use_bias=True)


@pytest.mark.parametrize("n", [1, 4, 7, 11])
def test_kernel_gradient_chunks(monkeypatch, n):
    """Batches that split into a loop of several chunks, one chunk, and a remainder."""
    # 4 images per chunk: n=4 one chunk, 7 -> 1 chunk + 3, 11 -> a loop of 2 + 3, 1 -> 1.
    monkeypatch.setattr(conv, "_CHUNK_BYTES", 4 * 5 * 6 * 3 * 4)
    for case in [((n, 5, 6, 3), 4, 3, 1, "SAME"), ((n, 5, 6, 3), 4, 3, 2, "SAME"),
                 ((n, 9, 10, 3), 4, 7, 4, ((3, 3), (3, 3)))]:
        _check_against_flax(False, case, use_bias=False)


def test_fast_path_has_no_xla_kernel_gradient():
    """The fast kernel gradient is matmuls: no conv in it (a check that it is really used)."""
    x, kernel = random((4, 12, 16, 32), 0), random((3, 3, 32, 32), 1)
    for strides in (1, 2):
        for impl, expected_convs in (("xla", 3), ("fast", 2)):  # forward, input grad (, kernel)
            grad = jax.grad(lambda x, k, impl=impl, s=strides: jnp.sum(
                conv.conv2d(x, k, s, "SAME", impl) ** 2), argnums=(0, 1))
            hlo = jax.jit(grad).lower(x, kernel).as_text()
            convs = hlo.count("stablehlo.convolution")
            if impl == "fast" and strides == 2:
                expected_convs = 1 + 4  # the input gradient by phases: one conv per phase
            assert convs == expected_convs, (impl, strides, convs)


def test_unknown_impl():
    with pytest.raises(ValueError, match="conv impl"):
        conv.conv2d(jnp.zeros((1, 4, 4, 2)), jnp.zeros((3, 3, 2, 2)), 1, "SAME", "cudnn")
    with pytest.raises(ValueError, match="conv impl"):
        conv.conv_transpose2d(jnp.zeros((1, 4, 4, 2)), jnp.zeros((3, 3, 2, 2)), 2, "SAME", "x")


# -- the models ----------------------------------------------------------------------------


def _config(impl, **overrides):
    cfg = models.default_model_config()
    cfg.conv_impl = impl
    cfg.update(overrides)
    return cfg


def test_default_is_fast_and_old_configs_work():
    assert models.default_model_config().conv_impl == "fast"
    old = checkpoints.config_to_dict(default.get_config())
    del old["model"]["conv_impl"]  # a config saved before the field existed
    cfg = checkpoints.upgrade_config(old).model
    assert cfg.conv_impl == "xla"  # what such a config meant: plain nn.Conv
    images = jnp.zeros((2, 96, 128, 3), jnp.uint8)
    variables = jax.eval_shape(lambda: models.Encoder(cfg).init(jax.random.key(0), images,
                                                                train=False))
    assert variables["params"]["stem_conv"]["kernel"].shape[:3] == (7, 7, 3)


@pytest.mark.slow
@pytest.mark.parametrize("grayscale", [False, True])
def test_autoencoder_impls_agree(grayscale):
    """Paper-sized AutoEncoder, train mode: outputs, batch statistics and gradients."""
    images = jnp.asarray(np.random.default_rng(0).integers(0, 256, (3, 96, 128, 3), np.uint8))
    init = models.init_autoencoder_variables(_config("xla", grayscale=grayscale),
                                             jax.random.key(0), batch_size=3)
    results = {}
    for impl in conv.IMPLS:
        model = models.AutoEncoder(_config(impl, grayscale=grayscale))
        # Identical parameter trees and initial values whichever the implementation.
        assert_trees_close(models.init_autoencoder_variables(
            _config(impl, grayscale=grayscale), jax.random.key(0), batch_size=3),
            init, rtol=0, atol=0)

        def loss(params, model=model):
            out, updates = model.apply({"params": params, "batch_stats": init["batch_stats"]},
                                       images, train=True, mutable=["batch_stats"])
            target = models.to_model_input(images, grayscale)
            return jnp.mean(jnp.square(out - target)), (out, updates)

        (value, aux), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(init["params"])
        results[impl] = (value, aux, grads)
    (v0, aux0, g0), (v1, aux1, g1) = results["xla"], results["fast"]
    np.testing.assert_allclose(v1, v0, rtol=RTOL, atol=ATOL)
    assert_trees_close(aux1, aux0, scaled=True)
    assert_trees_close(g1, g0, scaled=True)


def test_masked_encoder_impls_agree():
    """Paper-sized Encoder with a padding mask (as in the DT): embeddings, stats, gradients."""
    rng = np.random.default_rng(1)
    images = jnp.asarray(rng.integers(0, 256, (4, 96, 128, 3), np.uint8))
    mask = jnp.array([True, True, False, True])
    init = models.Encoder(_config("xla")).init(jax.random.key(2), images, train=False)
    results = {}
    for impl in conv.IMPLS:
        encoder = models.Encoder(_config(impl))

        def loss(params, images, encoder=encoder):
            out, updates = encoder.apply({"params": params, "batch_stats": init["batch_stats"]},
                                         images, train=True, mask=mask,
                                         mutable=["batch_stats"])
            return jnp.sum(jnp.sin(out) * mask[:, None]), (out, updates)

        results[impl] = jax.jit(jax.value_and_grad(loss, has_aux=True))(init["params"], images)
    assert_trees_close(results["fast"], results["xla"], scaled=True)


@pytest.mark.slow
def test_decision_transformer_impls_agree():
    """A small DT trained end to end: outputs and every gradient."""
    from tests.conftest import random_batch, tiny_config

    batch = random_batch(tiny_config(), 2, 5)
    variables = models.init_variables(tiny_config(conv_impl="xla"), jax.random.key(0))
    grads = {}
    for impl in conv.IMPLS:
        model = models.DecisionTransformer(tiny_config(conv_impl=impl))

        def loss(params, model=model):
            out, _ = model.apply({**variables, "params": params}, batch, train=True,
                                 mutable=["batch_stats"], rngs={"dropout": jax.random.key(1)})
            return sum(jnp.sum(v) for v in out.values())

        grads[impl] = jax.jit(jax.value_and_grad(loss))(variables["params"])
    assert_trees_close(grads["fast"], grads["xla"], scaled=True)
