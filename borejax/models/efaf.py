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

DECODER_CHANNELS = (16, 32, 64, 128, 256)  # fine → coarse


class SCE(nn.Module):
    """Spatial Channel Enhancement: x + 1x1(GELU(1x1(dw3x3 x2-expanding(x))))."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        if layers.use_shifted():
            y = conv(2 * c, 3, groups=c, name="conv_0_0")(x)  # zero padding, channel multiplier 2
            y = conv(2 * c, 1, name="conv_0_1")(y)
        else:
            # Grouped-conv path (ONNX export, GPU): the multiplier-2 depthwise conv as its even and
            # odd output channels (two multiplier-1 depthwise convs of x), each through its rows
            # of the 1x1 conv, summed. The same products; ONNX Runtime then needs no channel
            # Gather (with a layout reorder on each side) and fuses the sum into the second Conv.
            dw_k, dw_b = layers.ConvParams(2 * c, 3, name="conv_0_0")()
            pw_k, pw_b = layers.ConvParams(2 * c, 1, 2 * c, name="conv_0_1")()
            even = layers.grouped_conv(x, dw_k[..., 0::2], 1, groups=c) + dw_b[0::2]
            odd = layers.grouped_conv(x, dw_k[..., 1::2], 1, groups=c) + dw_b[1::2]
            y = (layers.grouped_conv(even, pw_k[:, :, 0::2], 0) + pw_b) + layers.grouped_conv(odd, pw_k[:, :, 1::2], 0)
        return x + conv(c, 1, name="conv_1")(layers.gelu(y))


class ConvBlock3x3(nn.Module):
    """Reflection pad 1 + 3x3 VALID conv (+ ELU): the decoder's `Conv3x3` / `ConvBlock`."""

    features: int
    activate: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = conv(self.features, 3, padding=0, name="conv")(layers.reflect_pad(x))
        return layers.elu(x) if self.activate else x


class Conv1x1ELU(nn.Module):
    """`deconvs.N.conv`: 1x1 conv + ELU."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return layers.elu(conv(self.features, 1, name="conv")(x))


class UpConv(nn.Module):
    """`upconvs3.N.conv.conv`: the fusion conv (reflection pad, 3x3, ELU)."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return ConvBlock3x3(self.features, name="conv")(x)


class EFAFDecoder(nn.Module):
    """5 encoder features (strides 2..32) → disparity logits (B, H, W, 1) at input resolution."""

    channels: tuple[int, ...] = DECODER_CHANNELS

    @nn.compact
    def __call__(self, features: Sequence[jax.Array], train: bool = False) -> jax.Array:
        del train  # no BatchNorm or dropout in the decoder
        if len(features) != 5:
            raise ValueError(f"EFAFDecoder expects 5 encoder features, got {len(features)}")
        x = features[4]
        for cnt in range(5):
            width = self.channels[4 - cnt]
            x = Conv1x1ELU(width, name=f"deconvs_{cnt}")(x)
            x = SCE(name=f"localattentions_{cnt}")(layers.upsample2x_bilinear(x))
            if cnt < 4:
                skip = SCE(name=f"globalattentions_{cnt}")(features[3 - cnt])
                x = jnp.concatenate([x, skip], axis=-1)
            x = UpConv(width, name=f"upconvs3_{cnt}")(x)
        return ConvBlock3x3(1, activate=False, name="dispconvs_0")(x)


def disp_from_logits(disp_logits: jax.Array) -> jax.Array:
    """disp = 10·sigmoid(logits) + 0.01 (so depth lies in (1/10.01, 100))."""
    return 10.0 * jax.nn.sigmoid(disp_logits) + 0.01


def depth_from_logits(disp_logits: jax.Array) -> jax.Array:
    return 1.0 / disp_from_logits(disp_logits)
