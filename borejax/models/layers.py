"""Small layers shared by the borejax networks, written to be exact and ONNX-export friendly.

Everything is NHWC. PyTorch-parity details live here once: explicit (symmetric) conv padding,
reflection padding, exact GELU, Hardswish, 2x bilinear upsampling with half-pixel centres and
BatchNorm's running variance. Layers whose op has a fast CPU form take an `ops` field
(`borejax.ops`, default `PLAIN`) and run it; their variables are the same either way.
"""

from __future__ import annotations

from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from borejax import input_size
from borejax.ops import PLAIN, Ops

# PyTorch BatchNorm2d(momentum=0.1, eps=1e-5) in flax terms.
BN_MOMENTUM = 0.9
BN_EPS = 1e-5
LN_EPS = 1e-6  # the LayerNorms of the MPViT blocks


def hardswish(x: jax.Array) -> jax.Array:
    """x · relu6(x + 3) / 6, as torch.nn.Hardswish."""
    return x * jnp.clip(x + 3.0, 0.0, 6.0) * (1.0 / 6.0)


def gelu(x: jax.Array) -> jax.Array:
    """Exact GELU, x·(1 + erf(x/√2))/2, as torch.nn.GELU() computes it — not the tanh approximation.
    (jax.nn.gelu(approximate=False) goes through erfc, which is slower on CPU.)"""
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
    if not (input_size.is_valid(h) and input_size.is_valid(w)):
        raise ValueError(
            f"{what}: input height and width must be multiples of 32, got shape {tuple(x.shape)} "
            f"(H={h}, W={w}); resize or pad the image, e.g. to {input_size.nearest(h)}x"
            f"{input_size.nearest(w)}"
        )


# The initialisers of every kernel and bias, declared on each layer (flax's defaults: LeCun
# normal truncated at ±2σ, fan_in = Π of all kernel dims but the last; zero biases).
# `borejax.models.init.init_variables` draws the same distributions with numpy.
KERNEL_INIT = nn.initializers.lecun_normal()
BIAS_INIT = nn.initializers.zeros_init()


class ConvParams(nn.Module):
    """The variables of a conv (kernel (k, k, C_in / groups, F), bias (F,)), as nn.Conv /
    `DepthwiseConv` / `PointwiseConv` create them, returned instead of applied: for blocks whose
    op takes several convs' weights at once (`Ops.expand_pointwise`, `Ops.split_depthwise`)."""

    features: int
    kernel_size: int
    in_features: int = 1

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array]:
        k = self.kernel_size
        kernel = self.param("kernel", KERNEL_INIT, (k, k, self.in_features, self.features), jnp.float32)
        return kernel, self.param("bias", BIAS_INIT, (self.features,), jnp.float32)


class DepthwiseConv(nn.Module):
    """Depthwise k x k conv with channel multiplier `features // C_in` (output o reads input
    o // multiplier, as PyTorch groups=C_in), zero padding `padding`, variables as nn.Conv's."""

    features: int
    kernel_size: int = 3
    stride: int = 1
    padding: int | None = None
    use_bias: bool = True
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k = self.kernel_size
        if self.features % x.shape[-1]:
            raise ValueError(f"depthwise conv: {self.features} outputs is not a multiple of {x.shape[-1]} inputs")
        kernel = self.param("kernel", KERNEL_INIT, (k, k, 1, self.features), jnp.float32)
        bias = self.param("bias", BIAS_INIT, (self.features,), jnp.float32) if self.use_bias else None
        return self.ops.depthwise(x, kernel, bias, self.stride, k // 2 if self.padding is None else self.padding)


class PointwiseConv(nn.Module):
    """1x1 conv (stride s, no padding) with nn.Conv's variables (`kernel` (1, 1, C, F), `bias`)."""

    features: int
    stride: int = 1
    use_bias: bool = True
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", KERNEL_INIT, (1, 1, x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", BIAS_INIT, (self.features,), jnp.float32) if self.use_bias else None
        return self.ops.pointwise(x, kernel, bias, self.stride)


class Dense(nn.Module):
    """nn.Dense's variables (`kernel` (C, F), `bias`) and initialisers, computed by `ops.dense`
    (the bias inside the op: the CPU op's bias gradient avoids XLA:CPU's slow row reduction)."""

    features: int
    use_bias: bool = True
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", KERNEL_INIT, (x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", BIAS_INIT, (self.features,), jnp.float32) if self.use_bias else None
        return self.ops.dense(x, kernel, bias)


def conv(features: int, kernel_size: int = 1, *, stride: int = 1, padding: int | None = None,
         groups: int = 1, use_bias: bool = True, ops: Ops = PLAIN, name: str | None = None) -> nn.Module:
    """A conv named like the PyTorch layer it mirrors (padding defaults to k // 2): nn.Conv
    running `ops.conv`; a `DepthwiseConv` when `groups` > 1 (pass groups = input channels); a
    `PointwiseConv` for an unpadded 1x1 (same variables as nn.Conv's either way)."""
    p = kernel_size // 2 if padding is None else padding
    if groups > 1:
        return DepthwiseConv(features, kernel_size, stride, p, use_bias, ops, name=name)
    if kernel_size == 1 and p == 0:
        return PointwiseConv(features, stride, use_bias, ops, name=name)
    return nn.Conv(features, (kernel_size, kernel_size), strides=(stride, stride), padding=((p, p), (p, p)),
                   use_bias=use_bias, kernel_init=KERNEL_INIT, bias_init=BIAS_INIT,
                   conv_general_dilated=ops.conv, name=name)


class BatchNormTrain(nn.Module):
    """BatchNorm2d in training mode, computed by `ops.batch_norm`: nn.BatchNorm's variables
    (`scale`, `bias`; batch_stats `mean`, `var`) and output. The running variance takes the
    unbiased batch variance, n/(n-1) times the one that normalises (n values per channel), as
    PyTorch's BatchNorm2d does; nn.BatchNorm takes the biased one."""

    momentum: float = BN_MOMENTUM
    epsilon: float = BN_EPS
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        scale = self.param("scale", nn.initializers.ones_init(), (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (c,), jnp.float32)
        y, mean, var = self.ops.batch_norm(x, scale, bias, self.epsilon)
        if not self.is_initializing():
            ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
            n = x.size // c
            ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * var * (n / max(n - 1, 1))
        return y


def batch_norm(train: bool, name: str | None = None, ops: Ops = PLAIN) -> nn.Module:
    """BatchNorm2d (PyTorch's momentum, eps and running-variance update). Training uses
    `BatchNormTrain`; inference and the export use nn.BatchNorm on the running statistics (the
    same variables), which jax2onnx writes as one BatchNormalization node."""
    if train:
        return BatchNormTrain(momentum=BN_MOMENTUM, epsilon=BN_EPS, ops=ops, name=name)
    return nn.BatchNorm(use_running_average=True, momentum=BN_MOMENTUM, epsilon=BN_EPS, name=name)


class ConvBN(nn.Module):
    """Conv (no bias) + BatchNorm + optional activation: MPViT's Conv2d_BN (`conv`, `bn`)."""

    features: int
    kernel_size: int = 1
    stride: int = 1
    padding: int = 0
    act: Callable[[jax.Array], jax.Array] | None = None
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = conv(self.features, self.kernel_size, stride=self.stride, padding=self.padding,
                 use_bias=False, ops=self.ops, name="conv")(x)
        x = batch_norm(train, name="bn", ops=self.ops)(x)
        return self.act(x) if self.act is not None else x


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize_image(img: jax.Array) -> jax.Array:
    """[0, 1] RGB (..., 3) → ImageNet-normalised."""
    mean = jnp.asarray(IMAGENET_MEAN, dtype=img.dtype)
    std = jnp.asarray(IMAGENET_STD, dtype=img.dtype)
    return (img - mean) / std
