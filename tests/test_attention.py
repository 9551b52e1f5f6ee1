"""Blocked causal attention (jaxkart.attention) equals plain masked attention, gradients too."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxkart import attention, models


def plain_attention(q, k, v, allowed, keep=None, rate=0.0):
    """The reference: softmax over every key, masked, then dropout by a full keep mask."""
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
    w = jax.nn.softmax(jnp.where(allowed, logits, attention.MASKED_LOGIT), axis=-1)
    if keep is not None:
        w = jnp.where(keep, w / (1.0 - rate), 0.0)
    return jnp.transpose(jnp.einsum("bhqk,bkhd->bhqd", w, v), (0, 2, 1, 3))


def causal_padded_mask(b, length, valid_lengths):
    causal = jnp.tril(jnp.ones((length, length), bool))
    valid = jnp.arange(length)[None] < jnp.asarray(valid_lengths)[:, None]
    return causal[None, None] & valid[:, None, None, :]


def qkv(b, length, heads, hd, seed=0):
    keys = jax.random.split(jax.random.key(seed), 3)
    return [jax.random.normal(key, (b, length, heads, hd)) for key in keys]


def valid_rows(x, valid_lengths):
    """Only the queries that allow some key (padding rows differ by design)."""
    mask = np.arange(x.shape[1])[None] < np.asarray(valid_lengths)[:, None]
    return np.asarray(x)[mask]


@pytest.mark.parametrize("block", [3, 7, 16, 50, 64])
def test_equals_plain_attention_with_gradients(block):
    b, length, heads, hd, lengths = 2, 50, 2, 8, [50, 37]
    q, k, v = qkv(b, length, heads, hd)
    allowed = causal_padded_mask(b, length, lengths)
    out = attention.blocked_causal_attention(q, k, v, allowed, block=block)
    ref = plain_attention(q, k, v, allowed)
    np.testing.assert_allclose(valid_rows(out, lengths), valid_rows(ref, lengths),
                               rtol=1e-5, atol=1e-6)
    # Gradients of a loss over the valid rows (the padding rows are masked out downstream).
    weights = jax.random.normal(jax.random.key(9), out.shape)
    row = (jnp.arange(length)[None] < jnp.asarray(lengths)[:, None])[..., None, None]

    def loss(fn, q, k, v):
        return jnp.sum(jnp.where(row, fn(q, k, v) * weights, 0.0))

    blocked = jax.jit(jax.grad(lambda *a: loss(lambda q, k, v: attention.blocked_causal_attention(
        q, k, v, allowed, block=block), *a), argnums=(0, 1, 2)))(q, k, v)
    reference = jax.jit(jax.grad(lambda *a: loss(lambda q, k, v: plain_attention(
        q, k, v, allowed), *a), argnums=(0, 1, 2)))(q, k, v)
    for got, want in zip(blocked, reference, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    assert float(jnp.abs(blocked[1]).max()) > 0  # the check is not vacuous


def test_dropout_equals_plain_attention_with_the_same_keep_mask():
    b, length, heads, hd, block, rate = 1, 24, 1, 4, 10, 0.3
    q, k, v = qkv(b, length, heads, hd, seed=1)
    allowed = causal_padded_mask(b, length, [length])
    rng = jax.random.key(5)
    masks = attention.dropout_keep_masks(rng, b * heads, length, block, rate)
    full = np.ones((b * heads, length, length), bool)
    for (s, e), m in zip(attention.block_bounds(length, block), masks, strict=True):
        full[:, s:e, :e] = np.asarray(m)
    keep = jnp.asarray(full.reshape(b, heads, length, length))
    kept = float(np.mean([np.asarray(m).mean() for m in masks]))
    assert 0.5 < kept < 0.9  # about 1 - rate of the entries are kept

    def blocked(q, k, v):
        return attention.blocked_causal_attention(q, k, v, allowed, block=block,
                                                  dropout_rate=rate, dropout_rng=rng)

    def reference(q, k, v):
        return plain_attention(q, k, v, allowed, keep=keep, rate=rate)

    np.testing.assert_allclose(blocked(q, k, v), reference(q, k, v), rtol=1e-5, atol=1e-6)
    weights = jax.random.normal(jax.random.key(3), (b, length, heads, hd))
    got = jax.grad(lambda *a: jnp.sum(blocked(*a) * weights), argnums=(0, 1, 2))(q, k, v)
    want = jax.grad(lambda *a: jnp.sum(reference(*a) * weights), argnums=(0, 1, 2))(q, k, v)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5)
    other = attention.blocked_causal_attention(q, k, v, allowed, block=block, dropout_rate=rate,
                                               dropout_rng=jax.random.key(6))
    assert float(jnp.abs(other - blocked(q, k, v)).max()) > 1e-3


def test_bad_block_and_cross_attention_are_refused():
    q, k, v = qkv(1, 8, 1, 4)
    allowed = causal_padded_mask(1, 8, [8])
    with pytest.raises(ValueError, match="positive"):
        attention.blocked_causal_attention(q, k, v, allowed, block=0)
    with pytest.raises(ValueError, match="self-attention"):
        attention.blocked_causal_attention(q[:, :3], k, v, allowed[:, :, :3], block=4)


def test_decision_transformer_same_outputs_and_gradients_as_plain_attention():
    from configs import default

    config = default.get_config().model
    default.tiny_model(config)
    config.n_layers, config.n_heads = 2, 2
    config.dropout = 0.0
    config.frozen_encoder = True  # the transformer is what differs: skip the CNN's compile
    b, t = 2, 9
    rng = np.random.default_rng(0)
    batch = {
        "image_embeddings": rng.normal(size=(b, t, config.image_embed_dim)).astype(np.float32),
        "velocity": rng.normal(size=(b, t, 3)).astype(np.float32),
        "rotation": rng.normal(size=(b, t, 4)).astype(np.float32),
        "actions": rng.uniform(size=(b, t, 4)).astype(np.float32),
        "returns_to_go": rng.normal(size=(b, t)).astype(np.float32),
        "timesteps": np.tile(np.arange(t, dtype=np.int32), (b, 1)),
        "mask": np.arange(t)[None] < np.array([[t], [6]]),
    }
    plain_config = config.copy_and_resolve_references()
    plain_config.attention_block = 0
    config.attention_block = 4  # 27 tokens: 7 blocks, the last one short
    variables = models.init_variables(config, jax.random.key(0))

    def loss(params, cfg):
        out, _ = models.DecisionTransformer(cfg).apply(
            {**variables, "params": params}, batch, train=True, mutable=["batch_stats"],
            rngs={"dropout": jax.random.key(1)})
        valid = batch["mask"][..., None]
        return sum(jnp.sum(jnp.where(valid if o.ndim == 3 else batch["mask"], o, 0.0) ** 2)
                   for o in out.values())

    got = jax.jit(jax.grad(lambda p: loss(p, config)))(variables["params"])
    want = jax.jit(jax.grad(lambda p: loss(p, plain_config)))(variables["params"])
    flat_got, flat_want = jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)
    assert len(flat_got) == len(flat_want) > 10
    for g, w in zip(flat_got, flat_want, strict=True):
        np.testing.assert_allclose(g, w, rtol=2e-4, atol=2e-5)
    eval_out = models.DecisionTransformer(config).apply(variables, batch, train=False)
    eval_ref = models.DecisionTransformer(plain_config).apply(variables, batch, train=False)
    for name in eval_out:
        np.testing.assert_allclose(np.asarray(eval_out[name])[batch["mask"]],
                                   np.asarray(eval_ref[name])[batch["mask"]], rtol=1e-5,
                                   atol=1e-5)
