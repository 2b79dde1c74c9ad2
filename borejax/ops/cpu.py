"""The fast CPU op set: the same functions as `borejax.ops.plain`, written for XLA:CPU.

XLA:CPU's grouped convolution is many times slower than a sum of shifted, scaled copies; it
reduces over the major axes of an activation with a slow tree of reduce-windows; and it fuses
element-wise producers into every consumer of a tensor read many times. The kernels here step
around that, most with a written-out gradient (custom VJP). Same variables, same values up to
rounding; each is checked against its plain reference in tests/test_ops.py (value and gradient,
eagerly and under jit with fused producers). Numbers in BENCHMARKS.md.
"""

from __future__ import annotations

import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

# --- reductions -------------------------------------------------------------------------------


def _column_group(w_out: int, target: int = 8) -> int:
    """The largest divisor of w_out that is at most `target`."""
    return max(d for d in range(1, min(w_out, target) + 1) if w_out % d == 0)


def _column_partials(t: jax.Array, g: int) -> jax.Array:
    """(..., W, F) -> (R, W / g, F): Σ over groups of g neighbouring columns, inside the fusion
    that produces t (XLA:CPU reduces a short middle axis fast, a long or major one slowly)."""
    return t.reshape(-1, t.shape[-2] // g, g, t.shape[-1]).sum(2)


def _sum_partials(part: jax.Array) -> jax.Array:
    """(R, W', F) -> (F,): Σ over R as a matmul with a ones vector, then the small Σ over W'."""
    ones = jnp.ones((part.shape[0],), part.dtype)
    return (ones @ part.reshape(part.shape[0], -1)).reshape(part.shape[1], -1).sum(0)


def sum_rows(t: jax.Array) -> jax.Array:
    """Σ over all axes but the last, without XLA:CPU's slow reduction over major axes: a matmul
    with a ones vector; for NHWC arrays first Σ over groups of ≈ 8 columns inside one fusion."""
    if t.ndim < 3:
        t = t.reshape(-1, t.shape[-1])
        return jnp.ones((t.shape[0],), t.dtype) @ t
    return _sum_partials(_column_partials(t, _column_group(t.shape[-2])))


def _materialized(t: jax.Array) -> jax.Array:
    """t itself (exactly: each output is one product by 1 plus zeros), as the output of a matmul
    with the identity. XLA:CPU does not fuse across a dot, so t is computed once and stored.
    Without it, XLA fuses t's element-wise producer (for the CPE convs, the LayerNorm backward and
    the sum of the branches' cotangents) into each consumer and recomputes it for every tap
    (BENCHMARKS.md). jax.lax.optimization_barrier does not help; XLA:CPU removes it before fusion."""
    return t @ jnp.eye(t.shape[-1], dtype=t.dtype)


@jax.custom_vjp
def add_bias(y: jax.Array, b: jax.Array) -> jax.Array:
    """y + b over the last axis; the bias gradient is `sum_rows` of the cotangent."""
    return y + b


add_bias.defvjp(lambda y, b: (y + b, None), lambda _, dy: (dy, sum_rows(dy)))


def _with_bias(y: jax.Array, bias: jax.Array | None) -> jax.Array:
    return y if bias is None else add_bias(y, bias)


# --- depthwise convolution as a shifted sum ---------------------------------------------------


def _taps(xp: jax.Array, i: int, j: int, s: int, h_out: int, w_out: int) -> jax.Array:
    """xp[:, i + s·a, j + s·b, :] for the (h_out, w_out) output positions (a, b)."""
    return jax.lax.slice(xp, (0, i, j, 0), (xp.shape[0], i + s * (h_out - 1) + 1, j + s * (w_out - 1) + 1,
                                           xp.shape[3]), (1, s, s, 1))


def _shifted_sum(xp: jax.Array, w: jax.Array, s: int, h_out: int, w_out: int) -> jax.Array:
    """Σ_ij taps(xp, i, j) · w[i, j]: a k x k depthwise correlation of the padded xp, (k, k, C) w."""
    k = w.shape[0]
    y = None
    for i in range(k):
        for j in range(k):
            term = _taps(xp, i, j, s, h_out, w_out) * w[i, j]
            y = term if y is None else y + term
    return y


def _pad_repeat(x: jax.Array, p: int, mult: int) -> jax.Array:
    xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
    return jnp.repeat(xp, mult, axis=-1) if mult > 1 else xp


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def shifted_depthwise(x: jax.Array, kernel: jax.Array, k: int, s: int, p: int) -> jax.Array:
    """Depthwise k x k conv (stride s, zero padding p, channel multiplier kernel.shape[-1] / C)
    of NHWC x as a sum of k² shifted products.

    Its gradient is written out: the backward pass keeps only x and the kernel, computes dx as
    one more shifted sum (the cotangent, dilated by s and padded, against the flipped kernel) and
    the kernel's gradient with matmuls. With plain autodiff of the sum, XLA:CPU holds the k²
    products at once and reduces them slowly (about twice the temp memory, BENCHMARKS.md).
    """
    mult = kernel.shape[-1] // x.shape[-1]
    h_out, w_out = (x.shape[1] + 2 * p - k) // s + 1, (x.shape[2] + 2 * p - k) // s + 1
    return _shifted_sum(_pad_repeat(x, p, mult), kernel[:, :, 0], s, h_out, w_out)


def _shifted_depthwise_fwd(x, kernel, k, s, p):
    return shifted_depthwise(x, kernel, k, s, p), (x, kernel)


def _shifted_depthwise_bwd(k, s, p, res, dy):
    x, kernel = res
    dy = _materialized(dy)  # read k² times below
    b, h, w, c = x.shape
    mult = kernel.shape[-1] // c
    h_out, w_out = dy.shape[1], dy.shape[2]
    xp = _pad_repeat(x, p, mult)
    # Each tap's products summed over (b, h, w): per kernel row, one fusion forms the row's k
    # products side by side and sums them over groups of g columns; one ones-vector matmul then
    # sums all rows' partials over b·h. Fewer, larger ops than a fusion per tap (XLA:CPU pays
    # per op), and faster than one matmul over all b·h·w products (BENCHMARKS.md).
    f = dy.shape[-1]
    g = _column_group(w_out)
    rows = [_column_partials(jnp.stack([_taps(xp, i, j, s, h_out, w_out) * dy for j in range(k)], axis=3)
                             .reshape(b, h_out, w_out, k * f), g) for i in range(k)]  # (b·h, w/g, k·f) each
    dk = _sum_partials(jnp.stack(rows, axis=2).reshape(b * h_out, w_out // g, k * k * f))
    dk = dk.reshape(k, k, f)[:, :, None, :]
    # dx[a] = Σ_i dy_dilated[a + p - i] · w[i]: pad the dilated cotangent by k-1-p in front and
    # correlate it with the flipped kernel (negative end padding crops what no input reads).
    lo = k - 1 - p
    dyp = jax.lax.pad(dy, jnp.zeros((), dy.dtype), (
        (0, 0, 0), (lo, h + p - (h_out - 1) * s - 1, s - 1), (lo, w + p - (w_out - 1) * s - 1, s - 1), (0, 0, 0)))
    dx = _shifted_sum(dyp, kernel[::-1, ::-1, 0], 1, h, w)
    if mult > 1:
        dx = dx.reshape(b, h, w, c, mult).sum(-1)
    return dx, dk


shifted_depthwise.defvjp(_shifted_depthwise_fwd, _shifted_depthwise_bwd)


def depthwise(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, stride: int, padding: int) -> jax.Array:
    """`plain.depthwise` as a shifted sum (`shifted_depthwise`)."""
    return _with_bias(shifted_depthwise(x, kernel, kernel.shape[0], stride, padding), bias)


def split_depthwise(x: jax.Array, kernels: Sequence[jax.Array], biases: Sequence[jax.Array]) -> jax.Array:
    """`plain.split_depthwise` as one shifted sum per split (each with its own, smaller window)."""
    outs, start = [], 0
    for kernel, bias in zip(kernels, biases):
        width = kernel.shape[-1]
        outs.append(depthwise(x[..., start:start + width], kernel, bias, 1, kernel.shape[0] // 2))
        start += width
    return jnp.concatenate(outs, axis=-1)


# --- matmuls ----------------------------------------------------------------------------------


@jax.custom_vjp
def _dense(x: jax.Array, w: jax.Array, b: jax.Array | None) -> jax.Array:
    y = jnp.einsum("...c,cf->...f", x, w)
    return y if b is None else y + b


def _dense_fwd(x, w, b):
    return _dense(x, w, b), (x, w, b is None)


def _dense_bwd(res, dy):
    x, w, no_bias = res
    dy = jax.lax.optimization_barrier(dy)
    c, f = w.shape
    dy2 = dy.reshape(-1, f)
    dw = jnp.einsum("nc,nf->cf", x.reshape(-1, c), dy2)
    db = None if no_bias else sum_rows(dy2)
    return jnp.einsum("...f,cf->...c", dy, w), dw, db


_dense.defvjp(_dense_fwd, _dense_bwd)


def dense(x: jax.Array, kernel: jax.Array, bias: jax.Array | None) -> jax.Array:
    """(..., C) @ (C, F) (+ bias) with a written-out VJP.

    Under autodiff XLA:CPU fuses the transpose that the weight gradient Σ_n x[n]ᵀ dy[n] needs
    into whatever produced the cotangent (slices and adds from a pad or split, a GELU's
    derivative), and reduces the bias gradient over the rows with its slow column reduction.
    Here the cotangent is materialised first (an optimisation barrier), which leaves a plain
    transpose, and the bias gradient is a matmul with a ones vector (BENCHMARKS.md)."""
    return _dense(x, kernel, bias)


def pointwise(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, stride: int) -> jax.Array:
    """1x1 conv as a strided slice and `dense`: XLA:CPU computes a 1x1 convolution's weight
    gradient as a slow convolution, a matmul's as a fast one."""
    return dense(x if stride == 1 else x[:, ::stride, ::stride], kernel[0, 0], bias)


def expand_pointwise(x: jax.Array, dw_kernel: jax.Array, dw_bias: jax.Array, pw_kernel: jax.Array,
                     pw_bias: jax.Array) -> jax.Array:
    """`plain.expand_pointwise` as the multiplier-2 shifted sum, then `dense`."""
    return pointwise(depthwise(x, dw_kernel, dw_bias, 1, 1), pw_kernel, pw_bias, 1)


# --- batch norm -------------------------------------------------------------------------------


def _rows_mean(t: jax.Array) -> jax.Array:
    return sum_rows(t) / (t.size // t.shape[-1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def batch_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float):
    """`plain.batch_norm` (y, batch mean, batch variance), with every Σ over the rows, forward
    and backward, a `sum_rows`: XLA:CPU's own reduction over the major axes of an activation was
    a large share of the stage-2 step's op time (BENCHMARKS.md)."""
    return _bn_fwd(x, scale, bias, eps)[0]


def _bn_fwd(x, scale, bias, eps):
    mean = _rows_mean(x)
    var = jnp.maximum(0.0, _rows_mean(x * x) - mean * mean)
    rstd = jax.lax.rsqrt(var + eps)
    y = (x - mean) * (rstd * scale) + bias
    return (y, mean, var), (x, mean, rstd, scale)


def _bn_bwd(eps, res, cts):
    del eps
    x, mean, rstd, scale = res
    dy, dmean, dvar = cts
    m = x.size // x.shape[-1]
    xhat = (x - mean) * rstd
    dbias = sum_rows(dy)
    dscale = sum_rows(dy * xhat)
    # d/dx of the normalised output, plus the (usually zero) cotangents of the returned statistics
    dx = (scale * rstd) * (dy - (dbias + xhat * dscale) / m) + (dmean + 2.0 * dvar * (x - mean)) / m
    return dx, dscale, dbias


batch_norm.defvjp(_bn_fwd, _bn_bwd)


# --- max pool ---------------------------------------------------------------------------------


@jax.custom_vjp
def max_pool(x: jax.Array) -> jax.Array:
    """`plain.max_pool` (3x3, stride 2, padding 1) with a written-out gradient: each output's
    cotangent goes to the first maximum of its window in raster order (what autodiff's
    select-and-scatter picks), built from 9 strided slices and 9 interior-padded adds that XLA
    fuses. XLA:CPU's own VJP is a variadic reduce-window with four int32 index arrays and a
    scatter, a large share of the PoseNet step (BENCHMARKS.md)."""
    return nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))


def _max_pool_fwd(x):
    return max_pool(x), x


def _max_pool_bwd(x, dy):
    # The winner of each window is found here from x alone, by a running strict `>` over the taps:
    # comparing the taps with the forward's output instead (`tap == y`) lost the cotangent of
    # windows where no tap matched, which happened under jit because XLA fuses the producer of x
    # (BN + ReLU) into the forward's reduce-window and into these slices separately and the two
    # copies round differently (a third of the PoseNet stem's gradient at 64x96).
    xp = jax.lax.pad(x, jnp.array(-jnp.inf, x.dtype), ((0, 0, 0), (1, 1, 0), (1, 1, 0), (0, 0, 0)))
    h_out, w_out, hp, wp = dy.shape[1], dy.shape[2], xp.shape[1], xp.shape[2]
    best, winner = _taps(xp, 0, 0, 2, h_out, w_out), jnp.zeros(dy.shape, jnp.int8)
    for t in range(1, 9):
        tap = _taps(xp, t // 3, t % 3, 2, h_out, w_out)
        better = tap > best  # strict: a tie stays with the first maximum in raster order
        best, winner = jnp.where(better, tap, best), jnp.where(better, jnp.int8(t), winner)
    dxp = None
    for t in range(9):
        i, j = divmod(t, 3)
        # Interior padding 1 puts output (a, b)'s share at padded input (i + 2a, j + 2b).
        part = jax.lax.pad(jnp.where(winner == t, dy, jnp.zeros((), dy.dtype)), jnp.zeros((), dy.dtype), (
            (0, 0, 0), (i, hp - i - 2 * h_out + 1, 1), (j, wp - j - 2 * w_out + 1, 1), (0, 0, 0)))
        dxp = part if dxp is None else dxp + part
    return (dxp[:, 1:-1, 1:-1, :],)


max_pool.defvjp(_max_pool_fwd, _max_pool_bwd)


# --- dense convolution on small maps ----------------------------------------------------------

# XLA:CPU's convolution is far slower when its input or output map has 2 to 8 pixels than on
# a 3x3 map (forward and input gradient, any batch size, 512 channels; BENCHMARKS.md).
_SLOW_MAP_PIXELS = (2, 8)
_MIN_FAST_SIDE = 3


def conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
         dimension_numbers=None, feature_group_count=1, precision=None):
    """`lax.conv_general_dilated` as flax's `nn.Conv` calls it (pass it as its
    `conv_general_dilated`), stepping around XLA:CPU's slow convs on tiny maps.

    A conv on such a small map (PoseNet's layer4 and pose decoder at the smoke config's 64x96)
    runs on the input with zero rows and columns appended at the bottom and right, enough for an
    output of at least 3x3, and the extra outputs are cropped off. The appended zeros only reach
    the cropped outputs, so the kept values are the conv's own. Optimization barriers keep XLA
    from folding the pad and the crop back into a conv on the small map.

    The forward pass and the input gradient run one sample at a time (`lax.map`): on a widened
    map XLA's conv is a matmul whose row sums change with the number of rows when there are few
    of them, so a whole-batch conv would give a sample different bits when the batch is split
    over devices or processes, and the sharded step would drift from the 1-device step
    (tests/test_train.py). Only the kernel gradient, a sum over the batch anyway, runs on the
    whole batch. Any other conv is `lax.conv_general_dilated` itself.
    """
    call = functools.partial(jax.lax.conv_general_dilated, lhs_dilation=lhs_dilation, rhs_dilation=rhs_dilation,
                             dimension_numbers=dimension_numbers, feature_group_count=feature_group_count,
                             precision=precision)
    if (lhs.ndim != 4 or isinstance(padding, str)
            or any(d != 1 for d in tuple(lhs_dilation or ()) + tuple(rhs_dilation or ()))
            or jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers)
            != jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, ("NHWC", "HWIO", "NHWC"))):
        return call(lhs, rhs, window_strides, padding)
    kh, kw = rhs.shape[:2]
    (pt, pb), (pl, pr) = padding
    sh, sw = window_strides
    h, w = lhs.shape[1:3]
    h_out, w_out = (h + pt + pb - kh) // sh + 1, (w + pl + pr - kw) // sw + 1
    lo, hi = _SLOW_MAP_PIXELS
    if not (lo <= h * w <= hi or lo <= h_out * w_out <= hi):
        return call(lhs, rhs, window_strides, padding)
    eh, ew = max(0, _MIN_FAST_SIDE - h_out), max(0, _MIN_FAST_SIDE - w_out)

    def widened(x, k):
        xp = jax.lax.optimization_barrier(jnp.pad(x, ((0, 0), (0, eh * sh), (0, ew * sw), (0, 0))))
        return jax.lax.optimization_barrier(call(xp, k, window_strides, padding))[:, :h_out, :w_out, :]

    def per_sample(x, k):
        return jax.lax.map(lambda xi: widened(xi[None], k)[0], x)

    def bwd(res, dy):
        x, k = res
        dx = jax.lax.map(lambda a: jax.vjp(lambda xi: widened(xi[None], k), a[0])[1](a[1][None])[0], (x, dy))
        dk = jax.vjp(lambda k_: widened(x, k_), k)[1](dy)[0]
        return dx, dk

    f = jax.custom_vjp(per_sample)
    f.defvjp(lambda x, k: (per_sample(x, k), (x, k)), bwd)
    return f(lhs, rhs)
