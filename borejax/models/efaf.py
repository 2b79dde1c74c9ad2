"""The EFAF decoder of BoRe-Depth: SCE blocks and coarse-to-fine fusion (paper eq. 1-3).

PyTorch names: `deconvs` (1x1 + ELU), `localattentions` (SCE on the upsampled feature),
`globalattentions` (SCE on the encoder skip), `upconvs3` (fusion 3x3 + ELU), `dispconvs`.
List index `cnt` = 0..4 works at encoder scale 4 - cnt. The official model also builds a fifth
`globalattentions` block that its forward never uses; borejax leaves it out.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from borejax.models import layers
from borejax.models.layers import conv
from borejax.ops import PLAIN, Ops

DECODER_CHANNELS = (16, 32, 64, 128, 256)  # fine → coarse


class SCE(nn.Module):
    """Spatial Channel Enhancement: x + 1x1(GELU(1x1(dw3x3 x2-expanding(x)))) (`conv_0_0`,
    `conv_0_1`, `conv_1`); `Ops.expand_pointwise` runs the first two convs."""

    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        dw_kernel, dw_bias = layers.ConvParams(2 * c, 3, name="conv_0_0")()  # zero padding, channel multiplier 2
        pw_kernel, pw_bias = layers.ConvParams(2 * c, 1, 2 * c, name="conv_0_1")()
        y = self.ops.expand_pointwise(x, dw_kernel, dw_bias, pw_kernel, pw_bias)
        return x + conv(c, 1, ops=self.ops, name="conv_1")(layers.gelu(y))


class ConvBlock3x3(nn.Module):
    """Reflection pad 1 + 3x3 VALID conv (+ ELU): the decoder's `Conv3x3` / `ConvBlock`."""

    features: int
    activate: bool = True
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = conv(self.features, 3, padding=0, ops=self.ops, name="conv")(layers.reflect_pad(x))
        return layers.elu(x) if self.activate else x


class Conv1x1ELU(nn.Module):
    """`deconvs.N.conv`: 1x1 conv + ELU."""

    features: int
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return layers.elu(conv(self.features, 1, ops=self.ops, name="conv")(x))


class UpConv(nn.Module):
    """`upconvs3.N.conv.conv`: the fusion conv (reflection pad, 3x3, ELU)."""

    features: int
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return ConvBlock3x3(self.features, ops=self.ops, name="conv")(x)


class EFAFDecoder(nn.Module):
    """5 encoder features (strides 2..32) → disparity logits (B, H, W, 1) at input resolution.
    `ops`: the op set its layers run (`borejax.ops`)."""

    channels: tuple[int, ...] = DECODER_CHANNELS
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, features: Sequence[jax.Array], train: bool = False) -> jax.Array:
        del train  # no BatchNorm or dropout in the decoder
        if len(features) != 5:
            raise ValueError(f"EFAFDecoder expects 5 encoder features, got {len(features)}")
        ops = self.ops
        x = features[4]
        for cnt in range(5):
            width = self.channels[4 - cnt]
            x = Conv1x1ELU(width, ops, name=f"deconvs_{cnt}")(x)
            x = SCE(ops, name=f"localattentions_{cnt}")(layers.upsample2x_bilinear(x))
            if cnt < 4:
                skip = SCE(ops, name=f"globalattentions_{cnt}")(features[3 - cnt])
                x = jnp.concatenate([x, skip], axis=-1)
            x = UpConv(width, ops, name=f"upconvs3_{cnt}")(x)
        return ConvBlock3x3(1, activate=False, ops=ops, name="dispconvs_0")(x)


def disp_from_logits(disp_logits: jax.Array) -> jax.Array:
    """disp = 10·sigmoid(logits) + 0.01 (so depth lies in (1/10.01, 100))."""
    return 10.0 * jax.nn.sigmoid(disp_logits) + 0.01


def depth_from_logits(disp_logits: jax.Array) -> jax.Array:
    return 1.0 / disp_from_logits(disp_logits)
