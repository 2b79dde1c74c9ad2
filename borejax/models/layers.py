"""Small layers shared by the borejax networks, written to be exact and ONNX-export friendly.

Everything is NHWC. PyTorch-parity details live here once: explicit (symmetric) conv padding,
reflection padding, exact GELU, Hardswish, and 2x bilinear upsampling with half-pixel centres.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
from typing import Callable, Iterator, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# PyTorch BatchNorm2d(momentum=0.1, eps=1e-5) in flax terms.
BN_MOMENTUM = 0.9
BN_EPS = 1e-5
LN_EPS = 1e-6  # the LayerNorms of the MPViT blocks


def hardswish(x: jax.Array) -> jax.Array:
    """x · relu6(x + 3) / 6, as torch.nn.Hardswish."""
    return x * jnp.clip(x + 3.0, 0.0, 6.0) * (1.0 / 6.0)


def gelu(x: jax.Array) -> jax.Array:
    """Exact GELU, x·(1 + erf(x/√2))/2, as torch.nn.GELU() computes it — not the tanh approximation.
    (jax.nn.gelu(approximate=False) goes through erfc, about 3x slower on CPU.)"""
    return 0.5 * x * (1.0 + jax.lax.erf(x * np.float32(np.sqrt(0.5))))


def elu(x: jax.Array) -> jax.Array:
    return jax.nn.elu(x)


def relu(x: jax.Array) -> jax.Array:
    return jax.nn.relu(x)


def reflect_pad(x: jax.Array, pad: int = 1) -> jax.Array:
    """Reflection padding of H and W (torch.nn.ReflectionPad2d)."""
    return jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="reflect")


def _upsample2x_axis(x: jax.Array, axis: int) -> jax.Array:
    """2x linear upsampling along one axis, half-pixel centres, edges clamped.

    Output 2i samples source i - 1/4, output 2i+1 samples i + 1/4; PyTorch clamps the source index
    at the borders, which is what repeating the edge sample gives. Static slices only, so the graph
    exports with a symbolic batch.
    """
    n = x.shape[axis]
    first = jax.lax.slice_in_dim(x, 0, 1, axis=axis)
    last = jax.lax.slice_in_dim(x, n - 1, n, axis=axis)
    prev = jnp.concatenate([first, jax.lax.slice_in_dim(x, 0, n - 1, axis=axis)], axis=axis)
    nxt = jnp.concatenate([jax.lax.slice_in_dim(x, 1, n, axis=axis), last], axis=axis)
    even = 0.25 * prev + 0.75 * x
    odd = 0.75 * x + 0.25 * nxt
    out = jnp.stack([even, odd], axis=axis + 1)
    shape = list(x.shape)
    shape[axis] = 2 * n
    return out.reshape(shape)


def upsample2x_bilinear(x: jax.Array) -> jax.Array:
    """2x bilinear upsampling of (B, H, W, C), as F.interpolate(scale_factor=2, mode="bilinear",
    align_corners=False)."""
    return _upsample2x_axis(_upsample2x_axis(x, 1), 2)


def check_multiple_of_32(x: jax.Array, what: str) -> None:
    """Raise a ValueError naming the shape when H or W is not a multiple of 32."""
    if x.ndim != 4:
        raise ValueError(f"{what}: expected an NHWC batch (B, H, W, C), got shape {tuple(x.shape)}")
    h, w = x.shape[1], x.shape[2]
    if h % 32 or w % 32:
        raise ValueError(
            f"{what}: input height and width must be multiples of 32, got shape {tuple(x.shape)} "
            f"(H={h}, W={w}); resize or pad the image, e.g. to {max(32, round(h / 32) * 32)}x"
            f"{max(32, round(w / 32) * 32)}"
        )


_DEPTHWISE_IMPL = contextvars.ContextVar("borejax_depthwise_impl", default="auto")


@contextlib.contextmanager
def depthwise_impl(impl: str) -> Iterator[None]:
    """Choose how depthwise convs, 1x1 convs and Dense layers are traced: "shifted" (depthwise
    as a sum of k² shifted, scaled copies, 10-30x faster than XLA:CPU's grouped conv; 1x1 convs
    and Dense layers as `dense`, a matmul with a written-out VJP), "conv" (one conv or dot op
    each: what an ONNX / TensorRT export wants) or "auto" (shifted on CPU, conv elsewhere).
    Same variables either way."""
    if impl not in ("auto", "shifted", "conv"):
        raise ValueError(f"depthwise impl must be 'auto', 'shifted' or 'conv', got {impl!r}")
    token = _DEPTHWISE_IMPL.set(impl)
    try:
        yield
    finally:
        _DEPTHWISE_IMPL.reset(token)


def use_shifted() -> bool:
    """Whether depthwise and 1x1 convs run as shifted sums / matmuls here (see `depthwise_impl`)."""
    impl = _DEPTHWISE_IMPL.get()
    return impl == "shifted" or (impl == "auto" and jax.default_backend() == "cpu")


def grouped_conv(x: jax.Array, kernel: jax.Array, padding: int, groups: int = 1, stride: int = 1) -> jax.Array:
    """NHWC conv with an HWIO kernel, zero padding, `groups` feature groups (one ONNX Conv)."""
    return jax.lax.conv_general_dilated(x, kernel, (stride, stride), ((padding, padding), (padding, padding)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=groups)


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
    of NHWC x as a sum of k² shifted products: on XLA:CPU much faster than its grouped conv.

    Its gradient is written out (custom VJP): the backward pass keeps only x and the kernel,
    computes dx as one more shifted sum (the cotangent, dilated by s and padded, against the
    flipped kernel) and the kernel's gradient with matmuls. With plain autodiff of the sum,
    XLA:CPU holds the k² products at once and reduces them slowly: the DepthNet
    forward+backward at 12x128x160 needed 2.1x the temp memory (BENCHMARKS.md).
    """
    mult = kernel.shape[-1] // x.shape[-1]
    h_out, w_out = (x.shape[1] + 2 * p - k) // s + 1, (x.shape[2] + 2 * p - k) // s + 1
    return _shifted_sum(_pad_repeat(x, p, mult), kernel[:, :, 0], s, h_out, w_out)


def _shifted_depthwise_fwd(x, kernel, k, s, p):
    return shifted_depthwise(x, kernel, k, s, p), (x, kernel)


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


def _materialized(t: jax.Array) -> jax.Array:
    """t itself (exactly: each output is one product by 1 plus zeros), as the output of a matmul
    with the identity. XLA:CPU does not fuse across a dot, so t is computed once and stored.
    Without it, XLA fuses t's element-wise producer (for the CPE convs, the LayerNorm backward and
    the sum of the branches' cotangents) into each consumer and recomputes it for every tap: the
    CPE ops took 8.3% of the traced 256x320 train step, 3.7% with this (BENCHMARKS.md).
    jax.lax.optimization_barrier does not help; XLA:CPU removes it before fusion."""
    return t @ jnp.eye(t.shape[-1], dtype=t.dtype)


def _shifted_depthwise_bwd(k, s, p, res, dy):
    x, kernel = res
    dy = _materialized(dy)  # read k² times below
    b, h, w, c = x.shape
    mult = kernel.shape[-1] // c
    h_out, w_out = dy.shape[1], dy.shape[2]
    xp = _pad_repeat(x, p, mult)
    # Each tap's products summed over (b, h, w): per kernel row, one fusion forms the row's k
    # products side by side and sums them over groups of g columns; one ones-vector matmul then
    # sums all rows' partials over b·h. Fewer, larger ops than a fusion per tap (k + 2 instead
    # of k² + 2k: XLA:CPU pays per op) and 3-8x faster than one matmul over all b·h·w products
    # (BENCHMARKS.md).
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


def sum_rows(t: jax.Array) -> jax.Array:
    """Σ over all axes but the last. On the shifted path (`use_shifted`, the CPU) without
    XLA:CPU's slow reduction over major axes: a matmul with a ones vector; for NHWC arrays first
    Σ over groups of ≈ 8 columns inside one fusion. Elsewhere a plain sum."""
    if not use_shifted():
        return jnp.sum(t, axis=tuple(range(t.ndim - 1)))
    if t.ndim < 3:
        t = t.reshape(-1, t.shape[-1])
        return jnp.ones((t.shape[0],), t.dtype) @ t
    return _sum_partials(_column_partials(t, _column_group(t.shape[-2])))


@jax.custom_vjp
def max_pool3x3_s2(x: jax.Array) -> jax.Array:
    """ResNet's stem max pool (3x3, stride 2, padding 1, NHWC), the same values as nn.max_pool.

    Its gradient is written out: each output's cotangent goes to the first maximum of its window
    in raster order (what autodiff's select-and-scatter picks), built from 9 strided slices and
    9 interior-padded adds that XLA fuses. XLA:CPU's own VJP is a variadic reduce-window with
    four int32 index arrays and a scatter: about 68 ms of the 128x160 train step (BENCHMARKS.md).
    """
    return nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))


def _max_pool_fwd(x):
    return max_pool3x3_s2(x), x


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


max_pool3x3_s2.defvjp(_max_pool_fwd, _max_pool_bwd)


@jax.custom_vjp
def add_bias(y: jax.Array, b: jax.Array) -> jax.Array:
    """y + b over the last axis; the bias gradient is `sum_rows` of the cotangent."""
    return y + b


add_bias.defvjp(lambda y, b: (y + b, None), lambda _, dy: (dy, sum_rows(dy)))


class DepthwiseConv(nn.Module):
    """Depthwise k x k conv with channel multiplier `features // C_in` (output o reads input
    o // multiplier, as PyTorch groups=C_in), zero padding `padding`, variables as nn.Conv's."""

    features: int
    kernel_size: int = 3
    stride: int = 1
    padding: int | None = None
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s = self.kernel_size, self.stride
        p = k // 2 if self.padding is None else self.padding
        c = x.shape[-1]
        if self.features % c:
            raise ValueError(f"depthwise conv: {self.features} outputs is not a multiple of {c} inputs")
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, 1, self.features), jnp.float32)
        if use_shifted():
            y = shifted_depthwise(x, kernel, k, s, p)
        else:
            y = grouped_conv(x, kernel, p, groups=c, stride=s)
        if self.use_bias:
            bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
            y = add_bias(y, bias) if use_shifted() else y + bias
        return y


class ConvParams(nn.Module):
    """The variables of a conv (kernel (k, k, C_in / groups, F), bias (F,)), as nn.Conv /
    `DepthwiseConv` / `PointwiseConv` create them, returned instead of applied: for layers that
    rearrange a conv's kernel before using it (see `grouped_conv`)."""

    features: int
    kernel_size: int
    in_features: int = 1

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array]:
        k = self.kernel_size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, self.in_features, self.features),
                            jnp.float32)
        return kernel, self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)


@jax.custom_vjp
def dense(x: jax.Array, w: jax.Array, b: jax.Array | None) -> jax.Array:
    """(..., C) @ (C, F) (+ b): Dense layers and 1x1 convs on the CPU, with a written-out VJP.

    Under autodiff XLA:CPU fuses the transpose that the weight gradient Σ_n x[n]ᵀ dy[n] needs
    into whatever produced the cotangent (slices and adds from a pad or split, a GELU's
    derivative), and reduces the bias gradient over the rows with its slow column reduction.
    Here the cotangent is materialised first (an optimisation barrier), which leaves a plain
    transpose, and the bias gradient is a matmul with a ones vector. The DepthNet
    forward+backward ran 1.5x faster (BENCHMARKS.md)."""
    y = jnp.einsum("...c,cf->...f", x, w)
    return y if b is None else y + b


def _dense_fwd(x, w, b):
    return dense(x, w, b), (x, w, b is None)


def _dense_bwd(res, dy):
    x, w, no_bias = res
    dy = jax.lax.optimization_barrier(dy)
    c, f = w.shape
    dy2 = dy.reshape(-1, f)
    dw = jnp.einsum("nc,nf->cf", x.reshape(-1, c), dy2)
    db = None if no_bias else sum_rows(dy2)
    return jnp.einsum("...f,cf->...c", dy, w), dw, db


dense.defvjp(_dense_fwd, _dense_bwd)


class Dense(nn.Module):
    """nn.Dense's variables (`kernel` (C, F), `bias`) and initialisers; `dense` on the CPU."""

    features: int
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32) if self.use_bias else None
        if use_shifted():
            return dense(x, kernel, bias)
        # dot_general as nn.Dense writes it: jax2onnx makes a MatMul (an Einsum with an
        # ellipsis would not parse in TensorRT)
        y = jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))
        return y if bias is None else y + bias


class PointwiseConv(nn.Module):
    """1x1 conv (stride s, no padding) with nn.Conv's variables (`kernel` (1, 1, C, F), `bias`).

    On the CPU it is a strided slice and `dense`: XLA:CPU computes a 1x1 convolution's weight
    gradient as a slow convolution, a matmul's as a fast one."""

    features: int
    stride: int = 1
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        s = self.stride
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (1, 1, x.shape[-1], self.features),
                            jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32) if self.use_bias else None
        if use_shifted():
            return dense(x if s == 1 else x[:, ::s, ::s], kernel[0, 0], bias)
        y = grouped_conv(x, kernel, 0, stride=s)
        return y if bias is None else y + bias


# XLA:CPU's convolution is 30-80x slower when its input or output map has 2 to 8 pixels than on
# a 3x3 map (forward and input gradient, any batch size, 512 channels; BENCHMARKS.md, twelfth
# session). `small_map_conv` steps around it.
_SLOW_MAP_PIXELS = (2, 8)
_MIN_FAST_SIDE = 3


def small_map_conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                   dimension_numbers=None, feature_group_count=1, precision=None):
    """`lax.conv_general_dilated` as flax's `nn.Conv` calls it (NHWC, HWIO).

    On the shifted path (`use_shifted`), a conv on such a small map (PoseNet's layer4 and pose
    decoder at the smoke config's 64x96) runs on the input with zero rows and columns appended
    at the bottom and right, enough for an output of at least 3x3, and the extra outputs are
    cropped off. The appended zeros only reach the cropped outputs, so the kept values are the
    conv's own. Optimization barriers keep XLA from folding the pad and the crop back into a conv
    on the small map.

    The forward pass and the input gradient run one sample at a time (`lax.map`): on a widened
    map XLA's conv is a matmul whose row sums change with the number of rows when there are few
    of them, so a whole-batch conv would give a sample different bits when the batch is split
    over devices or processes, and the sharded step would drift from the 1-device step
    (tests/test_train.py). Only the kernel gradient, a sum over the batch anyway, runs on the
    whole batch.
    """
    call = functools.partial(jax.lax.conv_general_dilated, lhs_dilation=lhs_dilation, rhs_dilation=rhs_dilation,
                             dimension_numbers=dimension_numbers, feature_group_count=feature_group_count,
                             precision=precision)
    if (not use_shifted() or lhs.ndim != 4 or isinstance(padding, str)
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


def conv(features: int, kernel_size: int = 1, *, stride: int = 1, padding: int | None = None,
         groups: int = 1, use_bias: bool = True, name: str | None = None) -> nn.Conv:
    """A flax Conv named like the PyTorch layer it mirrors (padding defaults to k // 2).
    Depthwise (`groups` = input channels) convs are a `DepthwiseConv`; pass `groups` for those.
    Unpadded 1x1 convs are a `PointwiseConv` (same variables)."""
    p = kernel_size // 2 if padding is None else padding
    if groups > 1:
        return DepthwiseConv(features, kernel_size, stride, p, use_bias, name=name)
    if kernel_size == 1 and p == 0:
        return PointwiseConv(features, stride, use_bias, name=name)
    return nn.Conv(
        features,
        (kernel_size, kernel_size),
        strides=(stride, stride),
        padding=((p, p), (p, p)),
        feature_group_count=groups,
        use_bias=use_bias,
        conv_general_dilated=small_map_conv,
        name=name,
    )


def batch_norm(train: bool, name: str | None = None) -> nn.Module:
    """BatchNorm2d (PyTorch's momentum, eps and running-variance update). Training uses
    `BatchNormTrain`; inference and the export path use nn.BatchNorm on the running statistics
    (the same variables), which jax2onnx writes as one BatchNormalization node."""
    if train:
        return BatchNormTrain(momentum=BN_MOMENTUM, epsilon=BN_EPS, name=name)
    return nn.BatchNorm(use_running_average=True, momentum=BN_MOMENTUM, epsilon=BN_EPS, name=name)


def _rows_mean(t: jax.Array) -> jax.Array:
    return sum_rows(t) / (t.size // t.shape[-1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def batch_norm_train(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float):
    """Training-mode BatchNorm over all axes but the last: (y, batch mean, batch variance).

    As nn.BatchNorm computes it (variance E[x²] - E[x]², clipped at 0, y = (x - μ)·γ/√(σ²+ε) + β),
    but every Σ over the rows, forward and backward, is `sum_rows`: on the CPU, XLA lowers a
    reduction over the major axes of an activation to a slow tree of reduce-windows, which took
    ~15% of the stage-2 step's op time (BENCHMARKS.md)."""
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


batch_norm_train.defvjp(_bn_fwd, _bn_bwd)


class BatchNormTrain(nn.Module):
    """BatchNorm2d in training mode, computed by `batch_norm_train`: nn.BatchNorm's variables
    (`scale`, `bias`; batch_stats `mean`, `var`) and output. The running variance takes the
    unbiased batch variance, n/(n-1) times the one that normalises (n values per channel), as
    PyTorch's BatchNorm2d does; nn.BatchNorm takes the biased one."""

    momentum: float = BN_MOMENTUM
    epsilon: float = BN_EPS

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        scale = self.param("scale", nn.initializers.ones_init(), (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (c,), jnp.float32)
        y, mean, var = batch_norm_train(x, scale, bias, self.epsilon)
        if not self.is_initializing():
            ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
            n = x.size // c
            ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * var * (n / max(n - 1, 1))
        return y


class ConvBN(nn.Module):
    """Conv (no bias) + BatchNorm + optional activation: MPViT's Conv2d_BN (`conv`, `bn`)."""

    features: int
    kernel_size: int = 1
    stride: int = 1
    padding: int = 0
    act: Callable[[jax.Array], jax.Array] | None = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = conv(self.features, self.kernel_size, stride=self.stride, padding=self.padding,
                 use_bias=False, name="conv")(x)
        x = batch_norm(train, name="bn")(x)
        return self.act(x) if self.act is not None else x


def concat_channels(xs: Sequence[jax.Array]) -> jax.Array:
    return jnp.concatenate(list(xs), axis=-1)


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize_image(img: jax.Array) -> jax.Array:
    """[0, 1] RGB (..., 3) → ImageNet-normalised."""
    mean = jnp.asarray(IMAGENET_MEAN, dtype=img.dtype)
    std = jnp.asarray(IMAGENET_STD, dtype=img.dtype)
    return (img - mean) / std
