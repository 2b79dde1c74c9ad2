"""The reference op set: one lax conv / dot / reduce per op and autodiff for the gradient.

What an ONNX / TensorRT export traces (each op here is one or two ONNX nodes) and what a GPU
wants; the CPU kernels of `borejax.ops.cpu` are checked against these (tests/test_ops.py).
Everything is NHWC with HWIO kernels; depthwise kernels are (k, k, 1, C·multiplier), output
channel o reading input o // multiplier (PyTorch's groups = C_in).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def _with_bias(y: jax.Array, bias: jax.Array | None) -> jax.Array:
    return y if bias is None else y + bias


def grouped_conv(x: jax.Array, kernel: jax.Array, padding: int, groups: int = 1, stride: int = 1) -> jax.Array:
    """NHWC conv with an HWIO kernel, symmetric zero padding, `groups` feature groups (one ONNX Conv)."""
    return jax.lax.conv_general_dilated(x, kernel, (stride, stride), ((padding, padding), (padding, padding)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=groups)


conv = jax.lax.conv_general_dilated  # what nn.Conv calls by default


def depthwise(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, stride: int, padding: int) -> jax.Array:
    """Depthwise k x k conv, channel multiplier kernel.shape[-1] / C, as one grouped conv."""
    return _with_bias(grouped_conv(x, kernel, padding, groups=x.shape[-1], stride=stride), bias)


def pointwise(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, stride: int) -> jax.Array:
    """1x1 conv (kernel (1, 1, C, F), no padding) as one conv."""
    return _with_bias(grouped_conv(x, kernel, 0, stride=stride), bias)


def dense(x: jax.Array, kernel: jax.Array, bias: jax.Array | None) -> jax.Array:
    """(..., C) @ (C, F) (+ bias) as nn.Dense writes it: jax2onnx makes a MatMul (an Einsum with
    an ellipsis would not parse in TensorRT)."""
    return _with_bias(jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ()))), bias)


def batch_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float):
    """Training-mode BatchNorm over all axes but the last → (y, batch mean, batch variance), the
    formulas of nn.BatchNorm: variance E[x²] − E[x]² clipped at 0, y = (x − μ)·γ/√(σ² + ε) + β."""
    axes = tuple(range(x.ndim - 1))
    mean = jnp.mean(x, axes)
    var = jnp.maximum(0.0, jnp.mean(x * x, axes) - mean * mean)
    return (x - mean) * (jax.lax.rsqrt(var + eps) * scale) + bias, mean, var


def max_pool(x: jax.Array) -> jax.Array:
    """ResNet's stem max pool: 3x3, stride 2, padding 1."""
    return nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))


def expand_pointwise(x: jax.Array, dw_kernel: jax.Array, dw_bias: jax.Array, pw_kernel: jax.Array,
                     pw_bias: jax.Array) -> jax.Array:
    """SCE's first step: depthwise 3x3 with channel multiplier 2 (zero padding 1), then 1x1.

    Written as the depthwise conv's even and odd output channels (two multiplier-1 depthwise
    convs of x), each through its rows of the 1x1 conv, summed: the same products, but ONNX
    Runtime then needs no channel Gather (with a layout reorder on each side) and fuses the sum
    into the second Conv.
    """
    c = x.shape[-1]
    even = grouped_conv(x, dw_kernel[..., 0::2], 1, groups=c) + dw_bias[0::2]
    odd = grouped_conv(x, dw_kernel[..., 1::2], 1, groups=c) + dw_bias[1::2]
    return (grouped_conv(even, pw_kernel[:, :, 0::2], 0) + pw_bias) + grouped_conv(odd, pw_kernel[:, :, 1::2], 0)


def split_depthwise(x: jax.Array, kernels: Sequence[jax.Array], biases: Sequence[jax.Array]) -> jax.Array:
    """Depthwise convs (odd windows, 'same' zero padding) over consecutive channel splits of x,
    concatenated: ConvRelPosEnc's windows 3/5/7.

    One depthwise conv with the largest window, the smaller kernels embedded at its centre with
    zeros around them: the same sums, but one Conv instead of Slice/Conv/Concat per split, which
    costs ONNX Runtime a layout reorder per branch.
    """
    big = max(k.shape[0] for k in kernels)
    padded = [jnp.pad(k, ((d, d), (d, d), (0, 0), (0, 0))) for k in kernels for d in [(big - k.shape[0]) // 2]]
    return grouped_conv(x, jnp.concatenate(padded, axis=-1), big // 2, groups=x.shape[-1]) + jnp.concatenate(biases)


def sum_rows(t: jax.Array) -> jax.Array:
    """Σ over all axes but the last."""
    return jnp.sum(t, axis=tuple(range(t.ndim - 1)))
