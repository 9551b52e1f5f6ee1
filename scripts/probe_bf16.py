"""Does bfloat16 pay on this CPU? f32 vs bf16 matmuls, and the encoder's convolutions as bf16
im2col matmuls against jaxkart.conv's f32 path (forward + both gradients), median ms.

    python scripts/probe_bf16.py                # batch 600 (the bench's end-to-end step)
    python scripts/probe_bf16.py --batch 1      # one frame (the policy)

A probe, not a feature: it printed why the train step stays float32 (README, "Performance").
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from jaxkart import conv  # noqa: E402

BF16 = jnp.bfloat16


def median_ms(fn, repeats: int) -> float:
    for _ in range(2):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def _out_hw(in_hw, k, s, pads):
    return tuple((n + lo + hi - kk) // ss + 1 for n, kk, ss, (lo, hi) in zip(in_hw, k, s, pads))


def _patches(x, kh, kw, strides, pads, oh, ow):
    x = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    sh, sw = strides
    return jnp.concatenate([x[:, i:i + sh * (oh - 1) + 1:sh, j:j + sw * (ow - 1) + 1:sw]
                            for i in range(kh) for j in range(kw)], axis=-1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv_bf16(x, w, strides, pads):
    """A conv as one bf16 patch matmul (f32 accumulation); bf16 matmul gradients, f32 col2im."""
    return _conv_bf16_fwd(x, w, strides, pads)[0]


def _conv_bf16_fwd(x, w, strides, pads):
    kh, kw, _, cout = w.shape
    oh, ow = _out_hw(x.shape[1:3], (kh, kw), strides, pads)
    xb = x.astype(BF16)
    p = _patches(xb, kh, kw, strides, pads, oh, ow)
    y = jnp.einsum("nhwk,kd->nhwd", p, w.reshape(-1, cout).astype(BF16),
                   preferred_element_type=jnp.float32)
    return y, (xb, w)


def _conv_bf16_bwd(strides, pads, res, dy):
    xb, w = res
    kh, kw, cin, cout = w.shape
    _, h, wd, _ = xb.shape
    oh, ow = dy.shape[1:3]
    p = _patches(xb, kh, kw, strides, pads, oh, ow)
    dyb = dy.astype(BF16)
    dw = jnp.einsum("nhwk,nhwd->kd", p, dyb, preferred_element_type=jnp.float32)
    dp = jnp.einsum("nhwd,kd->nhwk", dyb, w.reshape(-1, cout).astype(BF16),
                    preferred_element_type=BF16)
    (sh, sw), hp, wp = strides, h + sum(pads[0]), wd + sum(pads[1])
    dx = 0.0
    for t, (i, j) in enumerate((i, j) for i in range(kh) for j in range(kw)):
        tap = dp[..., t * cin:(t + 1) * cin].astype(jnp.float32)
        dx = dx + lax.pad(tap, jnp.zeros((), jnp.float32),
                          ((0, 0, 0), (i, hp - i - (sh * (oh - 1) + 1), sh - 1),
                           (j, wp - j - (sw * (ow - 1) + 1), sw - 1), (0, 0, 0)))
    return dx[:, pads[0][0]:pads[0][0] + h, pads[1][0]:pads[1][0] + wd], dw.reshape(w.shape)


conv_bf16.defvjp(_conv_bf16_fwd, _conv_bf16_bwd)

# The reference encoder's convolutions (configs/full.py): input shape, kernel, stride, padding.
ENCODER_CONVS = [((96, 128, 3), (7, 7, 3, 16), (4, 4), ((3, 3), (3, 3))),
                 ((24, 32, 16), (3, 3, 16, 32), (1, 1), ((1, 1), (1, 1))),
                 ((24, 32, 32), (3, 3, 32, 32), (2, 2), ((0, 1), (0, 1))),
                 ((12, 16, 32), (3, 3, 32, 32), (1, 1), ((1, 1), (1, 1))),
                 ((12, 16, 32), (3, 3, 32, 64), (1, 1), ((1, 1), (1, 1))),
                 ((12, 16, 64), (3, 3, 64, 64), (2, 2), ((0, 1), (0, 1))),
                 ((6, 8, 64), (3, 3, 64, 128), (1, 1), ((1, 1), (1, 1))),
                 ((6, 8, 128), (3, 3, 128, 128), (2, 2), ((0, 1), (0, 1)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=600)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    n = 2048
    a = jnp.asarray(rng.normal(size=(n, n)).astype(np.float32))
    for dtype in (jnp.float32, BF16):
        x = a.astype(dtype)
        f = jax.jit(lambda x: jnp.dot(x, x, preferred_element_type=jnp.float32))
        ms = median_ms(lambda: f(x), 10)
        print(f"matmul {n}^2 {jnp.dtype(dtype).name}: {2 * n**3 / ms / 1e6:.0f} GFLOP/s")
    total = {"f32": 0.0, "bf16": 0.0}
    for in_shape, k_shape, strides, pads in ENCODER_CONVS:
        x = jnp.asarray(rng.normal(size=(args.batch, *in_shape)).astype(np.float32))
        w = jnp.asarray(0.1 * rng.normal(size=k_shape).astype(np.float32))
        oh, ow = _out_hw(in_shape[:2], k_shape[:2], strides, pads)
        ct = jnp.asarray(rng.normal(size=(args.batch, oh, ow, k_shape[3])).astype(np.float32))
        row = {}
        for name, fn in (("f32", lambda x, w: conv._conv(x, w, strides, pads)),
                         ("bf16", lambda x, w: conv_bf16(x, w, strides, pads))):
            step = jax.jit(lambda x, w, fn=fn: jax.vjp(fn, x, w))
            grads = jax.jit(lambda x, w, fn=fn: jax.vjp(fn, x, w)[1](ct))
            row[name] = (median_ms(lambda: step(x, w)[0], args.repeats)
                         + median_ms(lambda: grads(x, w), args.repeats))
            row[name + "_out"] = (fn(x, w),) + tuple(grads(x, w))
            total[name] += row[name]
        err = max(float(jnp.linalg.norm(u - v) / jnp.linalg.norm(u))
                  for u, v in zip(row["f32_out"], row["bf16_out"], strict=True))
        print(f"conv {k_shape[0]}x{k_shape[1]}/{strides[0]} {k_shape[2]}->{k_shape[3]} on "
              f"{in_shape[0]}x{in_shape[1]}: f32 {row['f32']:.2f} ms, bf16 im2col "
              f"{row['bf16']:.2f} ms (max relative error {err:.1e})")
    print(f"encoder convolutions, batch {args.batch}, forward + gradients: f32 "
          f"{total['f32']:.1f} ms, bf16 im2col {total['bf16']:.1f} ms "
          f"({total['bf16'] / total['f32']:.2f}x)")


if __name__ == "__main__":
    main()
