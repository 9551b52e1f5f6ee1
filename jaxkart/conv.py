"""2-D convolutions whose gradients are fast on XLA CPU; drop-ins for `nn.Conv`/`nn.ConvTranspose`.

XLA CPU runs a stride-1 NHWC convolution and its input gradient well (through YNNPACK), but
its kernel gradient badly: it becomes a convolution with the batch as the contracted feature
dimension, with both operands first transposed to batch-innermost layouts (e.g.
[C, H, W, N]), and strided convolutions' input gradients and transposed convolutions become
convolutions over zero-dilated inputs. On the paper's encoder that made the train step ~4x
slower than with a frozen encoder. `impl="fast"` reduces every convolution to a stride-1 one,
`_conv_s1`, whose custom gradient computes the kernel gradient as plain matmuls over batch
chunks (cache-sized, so they stay in cache and reuse one buffer), with no transposes:

  stride 1, k x k          ->  _conv_s1 directly
  1 x 1, any stride        ->  strided slice + one matmul (its gradient: a matmul and a pad)
  k x k, stride s > 1      ->  space-to-depth by s, then a ceil(k/s)-sized _conv_s1 over s*s*C
                               channels (the kernel zero-padded to a multiple of s)
  transposed, stride s     ->  sub-pixel (phase) decomposition: a _conv_s1 over the
                               undilated input with s*s*C_out output channels, depth-to-space

Everything is float32 and exact up to summation order (the tests compare with `nn.Conv` and
`nn.ConvTranspose` at rtol/atol 1e-5). `impl="xla"` is exactly flax's `lax` call.
Parameters are flax's: "kernel" [kh, kw, C_in, C_out] (C_in, C_out for ConvTranspose too, as
flax's default transpose_kernel=False) and an optional "bias" [C_out], with flax's default
initialisers, so checkpoints and initial values are interchangeable with nn.Conv/ConvTranspose.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

IMPLS = ("xla", "fast")
_DIMENSION_NUMBERS = ("NHWC", "HWIO", "NHWC")
# Bytes of one batch chunk of the kernel gradient's input (x padded, per chunk); a few chunks
# fit the 2 MiB L2 per core of the benchmark machine. Measured on the paper's encoder.
_CHUNK_BYTES = 1 << 20

Pads = tuple[tuple[int, int], tuple[int, int]]


def _pair(v: int | Sequence[int]) -> tuple[int, int]:
    return (v, v) if isinstance(v, int) else (int(v[0]), int(v[1]))


def _same_pads(size: int, k: int, s: int) -> tuple[int, int]:
    """lax's "SAME" padding of one dimension: output ceil(size / s), extra padding at the end."""
    total = max((-(-size // s) - 1) * s + k - size, 0)
    return total // 2, total - total // 2


def resolve_padding(padding: str | Sequence[tuple[int, int]], in_hw: Sequence[int],
                    kernel_hw: Sequence[int], strides: Sequence[int]) -> Pads:
    """"SAME" / "VALID" / explicit ((top, bottom), (left, right)) -> explicit pads, as lax does."""
    if isinstance(padding, str):
        if padding.upper() == "SAME":
            return tuple(_same_pads(n, k, s) for n, k, s in zip(in_hw, kernel_hw, strides,
                                                                strict=True))
        if padding.upper() == "VALID":
            return (0, 0), (0, 0)
        raise ValueError(f"unsupported padding {padding!r}")
    pads = tuple(_pair(p) for p in padding)
    if len(pads) != 2:
        raise ValueError(f"padding must have one (low, high) pair per spatial dim: {padding}")
    return pads


def _lax_conv(x: jax.Array, kernel: jax.Array, strides=(1, 1), pads: Pads = ((0, 0), (0, 0)),
              lhs_dilation=(1, 1)) -> jax.Array:
    return lax.conv_general_dilated(x, kernel, strides, pads, lhs_dilation=lhs_dilation,
                                    dimension_numbers=_DIMENSION_NUMBERS)


# -- the stride-1 core with matmul kernel gradients ------------------------------------------


def _chunk_size(n: int, image_bytes: int) -> int:
    """Images per kernel-gradient chunk: about _CHUNK_BYTES, preferring a divisor of n."""
    target = max(1, min(n, _CHUNK_BYTES // max(image_bytes, 1)))
    for b in range(target, max(1, target // 2) - 1, -1):  # a divisor close below the target
        if n % b == 0:
            return b
    return target


def _pad_hw(x: jax.Array, pads: Pads) -> jax.Array:
    """Zero-pads (or, for negative pads, crops) the two spatial dims of x [N, H, W, C]."""
    return lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), (*pads[0], 0), (*pads[1], 0), (0, 0, 0)))


def _kernel_grad_chunk(x: jax.Array, dy: jax.Array, kernel_shape, strides, pads: Pads):
    """sum over a chunk of x's windows (the taps) times dy: [kh, kw, C_in, C_out].

    x: [B, H, W, C_in] (unpadded; the pad fuses into the taps' slices); dy: [B, oh, ow, C_out].
    One matmul per tap, contracting B*oh*ow, instead of a [.., kh*kw*C_in] patch matrix.
    """
    kh, kw, cin, cout = kernel_shape
    (sh, sw), (b, oh, ow, _) = strides, dy.shape
    xp = _pad_hw(x, pads)
    dy2 = dy.reshape(b * oh * ow, cout)
    taps = []
    for i in range(kh):
        for j in range(kw):
            window = lax.slice(xp, (0, i, j, 0),
                               (b, i + (oh - 1) * sh + 1, j + (ow - 1) * sw + 1, cin),
                               (1, sh, sw, 1))
            taps.append(lax.dot_general(window.reshape(b * oh * ow, cin), dy2,
                                        (((0,), (0,)), ((), ()))))
    return jnp.stack(taps).reshape(kernel_shape)


def _kernel_grad(x: jax.Array, dy: jax.Array, kernel_shape, strides, pads: Pads) -> jax.Array:
    """The conv's kernel gradient, accumulated over batch chunks in a loop."""
    n = x.shape[0]
    b = _chunk_size(n, int(np.prod(x.shape[1:])) * x.dtype.itemsize)
    full = n // b
    grad = functools.partial(_kernel_grad_chunk, kernel_shape=kernel_shape, strides=strides,
                             pads=pads)

    def body(i, acc):
        return acc + grad(lax.dynamic_slice_in_dim(x, i * b, b),
                          lax.dynamic_slice_in_dim(dy, i * b, b))

    acc = jnp.zeros(kernel_shape, jnp.float32)
    if full == 1:
        acc = grad(x[:b], dy[:b])
    elif full > 1:
        acc = lax.fori_loop(0, full, body, acc)
    if n % b:
        acc = acc + grad(x[full * b:], dy[full * b:])
    return acc.astype(x.dtype)


def _input_grad(dy: jax.Array, kernel: jax.Array, in_hw, strides, pads: Pads) -> jax.Array:
    """The conv's input gradient: dy (zero-dilated by the strides) conv the flipped kernel."""
    kh, kw = kernel.shape[:2]
    flipped = jnp.transpose(kernel[::-1, ::-1], (0, 1, 3, 2))
    dx_pads = []
    for size, k, s, (lo, _), o in zip(in_hw, (kh, kw), strides, pads, dy.shape[1:3],
                                      strict=True):
        lo_dx = k - 1 - lo
        dx_pads.append((lo_dx, size + k - 1 - lo_dx - ((o - 1) * s + 1)))
    return _lax_conv(dy, flipped, pads=tuple(dx_pads), lhs_dilation=strides)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], pads: Pads) -> jax.Array:
    """lax's conv of x [N, H, W, C_in] with kernel [kh, kw, C_in, C_out], explicit pads."""
    return _lax_conv(x, kernel, strides, pads)


def _conv_fwd(x, kernel, strides, pads):
    return _lax_conv(x, kernel, strides, pads), (x, kernel)


def _conv_bwd(strides, pads, residuals, dy):
    x, kernel = residuals
    return (_input_grad(dy, kernel, x.shape[1:3], strides, pads),
            _kernel_grad(x, dy, kernel.shape, strides, pads))


_conv.defvjp(_conv_fwd, _conv_bwd)


def _conv_s1(x: jax.Array, kernel: jax.Array, pads: Pads) -> jax.Array:
    return _conv(x, kernel, (1, 1), pads)


# -- convolutions and transposed convolutions in terms of _conv_s1 ---------------------------


def _space_to_depth_conv(x: jax.Array, kernel: jax.Array, strides, pads: Pads) -> jax.Array:
    """A strided conv as a stride-1 conv over s_h x s_w space-to-depth blocks."""
    n, h, w, c = x.shape
    kh, kw, cin, cout = kernel.shape
    (sh, sw), ((pt, pb), (pl, pr)) = strides, pads
    oh, ow = (h + pt + pb - kh) // sh + 1, (w + pl + pr - kw) // sw + 1
    bh, bw = -(-kh // sh), -(-kw // sw)  # kernel size in blocks
    hp, wp = (oh + bh - 1) * sh, (ow + bw - 1) * sw  # padded input size the blocks cover
    # Pad (or crop: rows past the last window are never read) to whole blocks.
    xp = lax.pad(x, jnp.zeros((), x.dtype),
                 ((0, 0, 0), (pt, hp - h - pt, 0), (pl, wp - w - pl, 0), (0, 0, 0)))
    xs = xp.reshape(n, hp // sh, sh, wp // sw, sw, c).transpose(0, 1, 3, 2, 4, 5)
    xs = xs.reshape(n, hp // sh, wp // sw, sh * sw * c)
    kp = jnp.pad(kernel, ((0, bh * sh - kh), (0, bw * sw - kw), (0, 0), (0, 0)))
    ks = kp.reshape(bh, sh, bw, sw, cin, cout).transpose(0, 2, 1, 3, 4, 5)
    return _conv_s1(xs, ks.reshape(bh, bw, sh * sw * cin, cout), ((0, 0), (0, 0)))


def _pointwise_conv(x: jax.Array, kernel: jax.Array, strides, pads: Pads) -> jax.Array:
    """A 1x1 conv: (pad,) strided slice, one matmul."""
    if any(p for pair in pads for p in pair):
        x = lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), (*pads[0], 0), (*pads[1], 0),
                                                (0, 0, 0)))
    x = x[:, ::strides[0], ::strides[1]]
    return jnp.einsum("nhwc,cd->nhwd", x, kernel[0, 0])


def conv2d(x: jax.Array, kernel: jax.Array, strides: int | Sequence[int] = 1,
           padding: str | Sequence[tuple[int, int]] = "SAME", impl: str = "fast") -> jax.Array:
    """`lax.conv_general_dilated` in NHWC/HWIO: x [N, H, W, C_in], kernel [kh, kw, C_in, C_out]."""
    strides = _pair(strides)
    pads = resolve_padding(padding, x.shape[1:3], kernel.shape[:2], strides)
    if impl == "xla":
        return _lax_conv(x, kernel, strides, pads)
    if impl != "fast":
        raise ValueError(f"conv impl must be one of {IMPLS}, got {impl!r}")
    if kernel.shape[:2] == (1, 1):
        return _pointwise_conv(x, kernel, strides, pads)
    return _conv(x, kernel, strides, pads)


def _transpose_pads(padding, kernel_hw, strides) -> Pads:
    """Padding of the dilated input that `lax.conv_transpose` uses (as flax's ConvTranspose).

    "SAME" / "VALID" as lax's `_conv_transpose_padding`; explicit pairs are used as they are
    (lax's default, use_consistent_padding=False).
    """
    if not isinstance(padding, str):
        return tuple(_pair(p) for p in padding)
    pads = []
    for k, s in zip(kernel_hw, strides, strict=True):
        if padding.upper() == "SAME":
            total = k + s - 2
            lo = k - 1 if s > k - 1 else -(-total // 2)
        elif padding.upper() == "VALID":
            total, lo = k + s - 2 + max(k - s, 0), k - 1
        else:
            raise ValueError(f"unsupported padding {padding!r}")
        pads.append((lo, total - lo))
    return tuple(pads)


def _phase_taps(k: int, s: int, lo: int) -> tuple[int, np.ndarray]:
    """For a conv over an s-dilated input padded by `lo`, per output phase r = p mod s:

    out[s*q + r] = sum_e z[q + e] kernel[taps[e - e_min, r]] (taps == k: no tap, a zero).
    Returns (e_min, taps [n_offsets, s]).
    """
    pairs = [(r, i, (r + i - lo) // s) for r in range(s) for i in range(k) if (r + i - lo) % s == 0]
    offsets = [e for _, _, e in pairs]
    e_min = min(offsets)
    taps = np.full((max(offsets) - e_min + 1, s), k)
    for r, i, e in pairs:
        taps[e - e_min, r] = i
    return e_min, taps


def conv_transpose2d(x: jax.Array, kernel: jax.Array, strides: int | Sequence[int] = 1,
                     padding: str | Sequence[tuple[int, int]] = "SAME",
                     impl: str = "fast") -> jax.Array:
    """`lax.conv_transpose(x, kernel, strides, padding)` (flax ConvTranspose, no kernel flip)."""
    strides = _pair(strides)
    pads = _transpose_pads(padding, kernel.shape[:2], strides)
    if impl == "xla":
        return _lax_conv(x, kernel, pads=pads, lhs_dilation=strides)
    if impl != "fast":
        raise ValueError(f"conv impl must be one of {IMPLS}, got {impl!r}")
    if strides == (1, 1):
        return _conv_s1(x, kernel, pads)
    n, h, w, _ = x.shape
    kh, kw, cin, cout = kernel.shape
    (sh, sw), ((plo_h, phi_h), (plo_w, phi_w)) = strides, pads
    out_h = (h - 1) * sh + 1 + plo_h + phi_h - kh + 1
    out_w = (w - 1) * sw + 1 + plo_w + phi_w - kw + 1
    qh, qw = -(-out_h // sh), -(-out_w // sw)  # outputs per phase
    eh, taps_h = _phase_taps(kh, sh, plo_h)
    ew, taps_w = _phase_taps(kw, sw, plo_w)
    th, tw = taps_h.shape[0], taps_w.shape[0]
    # Phase kernel [th, tw, C_in, sh * sw * C_out] gathered from the kernel plus a zero tap.
    kz = jnp.pad(kernel, ((0, 1), (0, 1), (0, 0), (0, 0)))
    kc = kz[taps_h[:, None, :, None], taps_w[None, :, None, :]]  # [th, tw, sh, sw, cin, cout]
    kc = kc.transpose(0, 1, 4, 2, 3, 5).reshape(th, tw, cin, sh * sw * cout)
    # Input row q + e for q in [0, qh): pad (or crop) x to rows eh .. qh - 1 + eh + th - 1.
    pads_s1 = ((-eh, qh + eh + th - 1 - h), (-ew, qw + ew + tw - 1 - w))
    y = _conv_s1(x, kc, pads_s1)  # [n, qh, qw, sh * sw * cout]
    y = y.reshape(n, qh, qw, sh, sw, cout).transpose(0, 1, 3, 2, 4, 5)
    return y.reshape(n, qh * sh, qw * sw, cout)[:, :out_h, :out_w]


# -- flax modules ----------------------------------------------------------------------------


class Conv2D(nn.Module):
    """`nn.Conv` (2-D, NHWC, float32) with a selectable implementation; same parameters.

    Attributes: features, kernel_size, strides, padding ("SAME", "VALID" or ((t, b), (l, r))),
    use_bias, impl ("xla": lax's conv, as nn.Conv; "fast": see the module docstring), and the
    initialisers (flax's defaults).
    """

    features: int
    kernel_size: Sequence[int]
    strides: int | Sequence[int] = 1
    padding: str | Sequence[tuple[int, int]] = "SAME"
    use_bias: bool = True
    impl: str = "fast"
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()
    bias_init: nn.initializers.Initializer = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init,
                            (*_pair(self.kernel_size), x.shape[-1], self.features), jnp.float32)
        y = conv2d(x, kernel, self.strides, self.padding, self.impl)
        if self.use_bias:
            y = y + self.param("bias", self.bias_init, (self.features,), jnp.float32)
        return y


class ConvTranspose2D(nn.Module):
    """`nn.ConvTranspose` (2-D, NHWC, float32, transpose_kernel=False) with an `impl` switch."""

    features: int
    kernel_size: Sequence[int]
    strides: int | Sequence[int] = 1
    padding: str | Sequence[tuple[int, int]] = "SAME"
    use_bias: bool = True
    impl: str = "fast"
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()
    bias_init: nn.initializers.Initializer = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init,
                            (*_pair(self.kernel_size), x.shape[-1], self.features), jnp.float32)
        y = conv_transpose2d(x, kernel, self.strides, self.padding, self.impl)
        if self.use_bias:
            y = y + self.param("bias", self.bias_init, (self.features,), jnp.float32)
        return y
