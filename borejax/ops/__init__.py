"""Op sets: the few array ops whose fast form differs by backend, passed to the models as a value.

A model takes one `Ops` (field `ops`, default `PLAIN`) and hands it to its layers, as flax's
ResNet takes its `conv`; nothing reads a global. Two values:

- `PLAIN`: one lax conv / dot / reduce per op, autodiff for the gradient: what the ONNX export
  traces and what a GPU wants (`borejax.ops.plain`).
- `CPU`: XLA:CPU-fast kernels, most with written-out gradients (`borejax.ops.cpu`), the same
  values up to rounding and the same variables.

The program picks one (`for_backend`); tests/test_ops.py checks every CPU op against PLAIN's.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax

from borejax.ops import cpu, plain


@dataclasses.dataclass(frozen=True)
class Ops:
    """The ops a block may swap. NHWC activations, HWIO kernels; `bias` may be None where noted.

    Fields:
      name: "plain" or "cpu", for messages.
      conv: `lax.conv_general_dilated`'s signature, for `nn.Conv(conv_general_dilated=...)`.
      depthwise: (x, kernel (k, k, 1, C·m), bias | None, stride, padding) → depthwise conv,
        channel multiplier m (output o reads input o // m).
      pointwise: (x, kernel (1, 1, C, F), bias | None, stride) → 1x1 conv.
      dense: (x (..., C), kernel (C, F), bias | None) → x @ kernel + bias.
      batch_norm: (x, scale, bias, eps) → (y, batch mean, batch variance) of training-mode
        BatchNorm over all axes but the last (biased variance).
      max_pool: x → 3x3 stride-2 max pool with padding 1 (ResNet's stem).
      expand_pointwise: (x, dw_kernel (3, 3, 1, 2C), dw_bias, pw_kernel (1, 1, 2C, F), pw_bias)
        → 1x1 conv of the multiplier-2 depthwise 3x3 conv of x (SCE's first step).
      split_depthwise: (x, kernels, biases) → depthwise convs (odd windows, 'same' padding) over
        consecutive channel splits of x, concatenated (ConvRelPosEnc).
    """

    name: str
    conv: Callable
    depthwise: Callable
    pointwise: Callable
    dense: Callable
    batch_norm: Callable
    max_pool: Callable
    expand_pointwise: Callable
    split_depthwise: Callable

    def __repr__(self) -> str:
        return f"Ops({self.name!r})"


def _op_set(name: str, module) -> Ops:
    fields = [f.name for f in dataclasses.fields(Ops) if f.name != "name"]
    return Ops(name, **{f: getattr(module, f) for f in fields})


PLAIN = _op_set("plain", plain)
CPU = _op_set("cpu", cpu)


def for_backend(fast_cpu: bool = True) -> Ops:
    """`CPU` when `fast_cpu` and JAX's default backend is the CPU, else `PLAIN`."""
    return CPU if fast_cpu and jax.default_backend() == "cpu" else PLAIN


__all__ = ["CPU", "PLAIN", "Ops", "for_backend"]
