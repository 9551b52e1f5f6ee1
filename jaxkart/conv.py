"""2-D convolutions whose gradients are fast on XLA CPU; drop-ins for `nn.Conv`/`nn.ConvTranspose`.

XLA CPU runs an NHWC convolution and a stride-1 conv's input gradient reasonably (through
YNNPACK or Eigen), but computes a kernel gradient as a convolution that contracts over the
batch, after transposing both operands to batch-innermost layouts ([C, H, W, N]); a strided
conv's input gradient and a transposed conv become convolutions over zero-dilated inputs, which
run on a slow path. `impl="fast"` keeps the forward convolutions and replaces the rest:

  k x k conv, any stride   forward: lax's conv. Custom gradient (`_conv`):
                           - kernel: one matmul per tap (dy^T times the shifted, strided window
                             of x, contracting N*oh*ow), accumulated in a loop over batch chunks
                             of ~64 KiB so that the windows stay in cache; the 7x7/4 stem goes
                             through space-to-depth per chunk (4 taps over 48 channels, not 49
                             over 3). No transposes, no patch matrix.
                           - input: stride 1, lax's conv with the flipped kernel; strided, by
                             output phases (`_dilated_conv`): one stride-1 conv per phase with
                             only the taps that hit nonzeros, then depth-to-space.
  1 x 1 conv, any stride   strided slice + one matmul (its gradient: a matmul and a pad).
  transposed conv          by phases of stride-1 `_conv`s over the undilated input; with < 8
                           output channels (the decoder's 7x7/4 head) as one conv with
                           s*s*C_out outputs.

Tried and dropped (measured slower): space-to-depth forwards of the strided convs and of the
stem (YNNPACK runs the resulting 2x2 convs 2-3x slower than the strided ones); im2col by
strided slices + concatenate + one matmul (the 9x patch matrix costs more in memory traffic
and page faults than the matmul saves, forward and backward); `conv_general_dilated_patches`
(itself a convolution, 9-49x the FLOPs); two independent chunk loops or batched chunk matmuls
to use both cores (XLA runs loop bodies on one thread); larger chunks (256 KiB, 1 MiB:
slower end to end). float32 throughout: results equal nn.Conv's up to summation order.

Parameters are flax's: "kernel" [kh, kw, C_in, C_out] (C_in, C_out for ConvTranspose too, as
flax's default transpose_kernel=False) and an optional "bias" [C_out], with flax's default
initialisers and names, so checkpoints and initial values are interchangeable with
nn.Conv/nn.ConvTranspose. `impl="xla"` is exactly flax's lax call.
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
# Bytes of x per batch chunk of the kernel gradient (at least one image). Small chunks keep
# each chunk's windows and matmuls in L1/L2: 64 KiB was the best end to end on the paper's
# encoder (vs 256 KiB and 1 MiB), its kernel gradients 1.5-3x faster than XLA's.
_CHUNK_BYTES = 64 << 10

# Output channels below which a transposed conv's phases run as one combined conv (with zero
# taps) rather than one conv each: measured on the decoder, the 7x7/4 head (3 channels, 16
# phases) is 2-3x faster combined, its 16..64-channel 3x3/2 and 1x1/2 convs 1.1-3x per phase.
_NARROW = 8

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


# -- kernel gradients as matmuls, over batch chunks ------------------------------------------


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
    blocks_h, blocks_w = -(-kh // sh), -(-kw // sw)
    if kh * kw >= 4 * blocks_h * blocks_w:  # e.g. the 7x7/4 stem: 4 taps over 16x the channels
        return _kernel_grad_chunk_s2d(x, dy, kernel_shape, strides, pads)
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


def _kernel_grad_chunk_s2d(x: jax.Array, dy: jax.Array, kernel_shape, strides, pads: Pads):
    """_kernel_grad_chunk of a strided conv through space-to-depth: few taps, many channels.

    The padded chunk becomes [B, oh + bh - 1, ow + bw - 1, sh * sw * C_in] blocks, whose
    stride-1 kernel gradient ([bh, bw, sh * sw * C_in, C_out]) is the kernel's, zero-padded to
    whole blocks and reordered.
    """
    kh, kw, cin, cout = kernel_shape
    (sh, sw), (b, oh, ow, _) = strides, dy.shape
    (pt, _), (pl, _) = pads
    h, w = x.shape[1:3]
    bh, bw = -(-kh // sh), -(-kw // sw)
    hp, wp = (oh + bh - 1) * sh, (ow + bw - 1) * sw  # the padded rows/columns the windows read
    xp = _pad_hw(x, ((pt, hp - h - pt), (pl, wp - w - pl)))
    xs = xp.reshape(b, hp // sh, sh, wp // sw, sw, cin).transpose(0, 1, 3, 2, 4, 5)
    xs = xs.reshape(b, hp // sh, wp // sw, sh * sw * cin)
    g = _kernel_grad_chunk(xs, dy, (bh, bw, sh * sw * cin, cout), (1, 1), ((0, 0), (0, 0)))
    g = g.reshape(bh, bw, sh, sw, cin, cout).transpose(0, 2, 1, 3, 4, 5)
    return g.reshape(bh * sh, bw * sw, cin, cout)[:kh, :kw]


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


# -- convolutions over zero-dilated inputs, by phases ------------------------------------------


def _phase_taps(k: int, s: int, lo: int, r: int) -> tuple[list[int], int]:
    """Taps of output phase r of a 1-D conv over an s-dilated input padded by `lo`.

    out[s*q + r] = sum_t z[q + e0 + t] * kernel[taps[t]]: returns (taps, e0); taps may be empty.
    """
    taps = [i for i in range(k) if (r + i - lo) % s == 0]
    return taps, ((r + taps[0] - lo) // s if taps else 0)


def _dilated_conv(z: jax.Array, kernel: jax.Array, strides, lo: Sequence[int], out_hw,
                  conv_fn, combined: bool = False) -> jax.Array:
    """`conv_general_dilated(z, kernel, 1, pads, lhs_dilation=strides)` with outputs out_hw.

    The sub-pixel (phase) decomposition: output phase (r_h, r_w) is a stride-1 conv of the
    undilated z with the kernel taps that hit its nonzeros (no multiplications by the zeros),
    and the phases interleave (depth-to-space). `conv_fn(z, kernel, pads)` runs the stride-1
    convs. combined=True runs them as one conv with s_h*s_w*C_out outputs over the union of
    the offsets (zero taps where a phase has none): better when C_out alone is narrow.
    """
    n, zh, zw, _ = z.shape
    kh, kw, _, cout = kernel.shape
    (sh, sw), (out_h, out_w) = strides, out_hw
    qh, qw = -(-out_h // sh), -(-out_w // sw)  # outputs per phase
    phases_h = [_phase_taps(kh, sh, lo[0], r) for r in range(sh)]
    phases_w = [_phase_taps(kw, sw, lo[1], r) for r in range(sw)]

    def pads_for(e0, count, q, size):  # rows e0 .. q - 1 + e0 + count - 1 of z
        return -e0, q - 1 + e0 + count - 1 - (size - 1)

    if combined:
        e_h = min(e for taps, e in phases_h if taps), max(e + len(t) - 1 for t, e in phases_h if t)
        e_w = min(e for taps, e in phases_w if taps), max(e + len(t) - 1 for t, e in phases_w if t)
        th, tw = e_h[1] - e_h[0] + 1, e_w[1] - e_w[0] + 1
        idx_h = np.full((th, sh), kh)  # tap index per (offset, phase); k = a zero tap
        idx_w = np.full((tw, sw), kw)
        for idx, phases, e_min in ((idx_h, phases_h, e_h[0]), (idx_w, phases_w, e_w[0])):
            for r, (taps, e0) in enumerate(phases):
                for t, i in enumerate(taps):
                    idx[e0 + t - e_min, r] = i
        kz = jnp.pad(kernel, ((0, 1), (0, 1), (0, 0), (0, 0)))
        kc = kz[idx_h[:, None, :, None], idx_w[None, :, None, :]]  # [th, tw, sh, sw, cin, cout]
        kc = kc.transpose(0, 1, 4, 2, 3, 5).reshape(th, tw, -1, sh * sw * cout)
        y = conv_fn(z, kc, (pads_for(e_h[0], th, qh, zh), pads_for(e_w[0], tw, qw, zw)))
        y = y.reshape(n, qh, qw, sh, sw, cout)
    else:
        rows = []
        for taps_h, e0_h in phases_h:
            cols = []
            for taps_w, e0_w in phases_w:
                if not taps_h or not taps_w:
                    cols.append(jnp.zeros((n, qh, qw, cout), z.dtype))
                    continue
                sub = kernel[np.array(taps_h)][:, np.array(taps_w)]
                cols.append(conv_fn(z, sub, (pads_for(e0_h, len(taps_h), qh, zh),
                                             pads_for(e0_w, len(taps_w), qw, zw))))
            rows.append(jnp.stack(cols, axis=3))  # [n, qh, qw, sw, cout]
        y = jnp.stack(rows, axis=3)  # [n, qh, qw, sh, sw, cout]
    y = y.transpose(0, 1, 3, 2, 4, 5).reshape(n, qh * sh, qw * sw, cout)
    return y[:, :out_h, :out_w]


def _input_grad(dy: jax.Array, kernel: jax.Array, in_hw, strides, pads: Pads) -> jax.Array:
    """The conv's input gradient: dy, zero-dilated by the strides, conv the flipped kernel.

    Stride 1: one lax conv (YNNPACK). Strided: by phases (XLA's own dilated conv is slow).
    """
    kh, kw = kernel.shape[:2]
    flipped = jnp.transpose(kernel[::-1, ::-1], (0, 1, 3, 2))
    lo = (kh - 1 - pads[0][0], kw - 1 - pads[1][0])
    if strides == (1, 1):
        hi = tuple(size + k - 1 - low - o for size, k, low, o in zip(in_hw, (kh, kw), lo,
                                                                  dy.shape[1:3], strict=True))
        return _lax_conv(dy, flipped, pads=((lo[0], hi[0]), (lo[1], hi[1])))
    return _dilated_conv(dy, flipped, strides, lo, in_hw,
                         lambda z, k, p: _lax_conv(z, k, pads=p))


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
    """A stride-1 `_conv` (the signature `_dilated_conv` wants)."""
    return _conv(x, kernel, (1, 1), pads)


# -- the public functions -----------------------------------------------------------------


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
    kh, kw, _, cout = kernel.shape
    out_hw = tuple((size - 1) * s + 1 + lo + hi - k + 1
                   for size, s, (lo, hi), k in zip(x.shape[1:3], strides, pads, (kh, kw),
                                                   strict=True))
    return _dilated_conv(x, kernel, strides, (pads[0][0], pads[1][0]), out_hw, _conv_s1,
                         combined=cout < _NARROW)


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
