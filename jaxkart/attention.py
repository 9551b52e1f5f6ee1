"""Causal self-attention computed in query blocks, with a hand-written backward pass.

The Decision Transformer's whole-episode context is about 1800 tokens. Plain attention
materialises the full [L, L] logits and XLA CPU differentiates the two einsums with
transposed operands: on the 2-core benchmark machine the attention backward was most of the
frozen-encoder train step. Here the queries are split into blocks of `block` tokens; block i
(queries s..e-1) attends only to keys 0..e-1, the keys a causal mask can allow, so about half of
the [L, L] products are skipped. Each block sees all of its allowed keys at once, so its
softmax is exact (no online rescaling), and the result equals plain masked attention up to
float rounding (tests/test_attention.py). The backward pass (`jax.custom_vjp`) is the four
matmuls of attention's gradient per block, in plain row-major layouts.

Requirements: self-attention (Lq == Lk) under a mask that allows no key after its query (a
causal mask, possibly combined with padding or other masks). Rows that allow no key at all
(padding queries) get a uniform average over their block's keys instead of over every key;
they are masked out everywhere downstream.

Dropout on the attention weights takes one keep mask per block (`keep_masks`, made by
`dropout_keep_masks`), so only the computed blocks draw random bits. The masks differ from the
plain path's (the same distribution, other draws): a run resumed under another
`model.attention_block` goes on with other dropout masks.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

MASKED_LOGIT = -1e9  # as jaxkart.models: exp(-1e9 - max) is exactly 0 in float32


def block_bounds(length: int, block: int) -> list[tuple[int, int]]:
    """[(start, end), ...] of the query blocks of a `length`-token sequence."""
    if block <= 0:
        raise ValueError(f"attention block size must be positive, got {block}")
    return [(s, min(s + block, length)) for s in range(0, length, block)]


def dropout_keep_masks(rng, shape_bh: int, length: int, block: int, rate: float):
    """One bool keep mask [BH, e - s, e] per query block, each entry kept with 1 - rate.

    The bits come from an "rbg" key (XLA's RngBitGenerator) seeded from `rng`: cheaper on the
    CPU than the default threefry, and deterministic all the same.
    """
    rng = jax.random.wrap_key_data(jax.random.bits(rng, (4,), jnp.uint32), impl="rbg")
    return tuple(jax.random.bernoulli(jax.random.fold_in(rng, i), 1.0 - rate,
                                      (shape_bh, e - s, e))
                 for i, (s, e) in enumerate(block_bounds(length, block)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _core(q, k, v, allowed, block, rate, keep_masks):
    return _core_fwd(q, k, v, allowed, block, rate, keep_masks)[0]


def _core_fwd(q, k, v, allowed, block, rate, keep_masks):
    scale = 1.0 / jnp.sqrt(jnp.asarray(q.shape[-1], q.dtype))
    outs, weights = [], []
    for i, (s, e) in enumerate(block_bounds(q.shape[1], block)):
        logits = jnp.matmul(q[:, s:e], jnp.swapaxes(k[:, :e], 1, 2)) * scale
        w = jax.nn.softmax(jnp.where(allowed[:, s:e, :e], logits, MASKED_LOGIT), axis=-1)
        weights.append(w)
        if keep_masks is not None:
            w = jnp.where(keep_masks[i], w / (1.0 - rate), 0.0)
        outs.append(jnp.matmul(w, v[:, :e]))
    return jnp.concatenate(outs, axis=1), (q, k, v, allowed, keep_masks, tuple(weights))


def _core_bwd(block, rate, residuals, g):
    q, k, v, allowed, keep_masks, weights = residuals
    scale = 1.0 / jnp.sqrt(jnp.asarray(q.shape[-1], q.dtype))
    dq, dk, dv = [], jnp.zeros_like(k), jnp.zeros_like(v)
    for i, ((s, e), w) in enumerate(zip(block_bounds(q.shape[1], block), weights, strict=True)):
        gs = g[:, s:e]
        dropped = w if keep_masks is None else jnp.where(keep_masks[i], w / (1.0 - rate), 0.0)
        dv = dv.at[:, :e].add(jnp.matmul(jnp.swapaxes(dropped, 1, 2), gs))
        dw = jnp.matmul(gs, jnp.swapaxes(v[:, :e], 1, 2))
        if keep_masks is not None:
            dw = jnp.where(keep_masks[i], dw / (1.0 - rate), 0.0)
        ds = w * (dw - jnp.sum(dw * w, axis=-1, keepdims=True)) * scale  # softmax backward
        dq.append(jnp.matmul(ds, k[:, :e]))
        dk = dk.at[:, :e].add(jnp.matmul(jnp.swapaxes(ds, 1, 2), q[:, s:e]))
    return jnp.concatenate(dq, axis=1), dk, dv, None, None


_core.defvjp(_core_fwd, _core_bwd)


def blocked_causal_attention(q, k, v, allowed, *, block: int, dropout_rate: float = 0.0,
                             dropout_rng=None):
    """q, k, v [B, L, heads, hd]; allowed bool [B, 1 or heads, L, L] (no key after its query)
    -> [B, L, heads, hd], softmax(q k^T / sqrt(hd), masked) v, with dropout on the weights
    when `dropout_rng` is given."""
    b, length, heads, hd = q.shape
    if k.shape[1] != length or v.shape[1] != length:
        raise ValueError("blocked_causal_attention is self-attention: q, k, v of one length")

    def merge(x):  # [B, L, heads, hd] -> [B * heads, L, hd]
        return jnp.transpose(x, (0, 2, 1, 3)).reshape(b * heads, length, hd)

    allowed = jnp.broadcast_to(allowed, (b, heads, length, length)).reshape(
        b * heads, length, length)
    keep = None
    if dropout_rng is not None and dropout_rate > 0.0:
        keep = dropout_keep_masks(dropout_rng, b * heads, length, block, dropout_rate)
    out = _core(merge(q), merge(k), merge(v), allowed, int(block), float(dropout_rate), keep)
    return jnp.transpose(out.reshape(b, heads, length, hd), (0, 2, 1, 3))
