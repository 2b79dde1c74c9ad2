"""SegNet: the semantic teacher of stage 2 — MPViT-tiny with MLP ratio 4 plus a light FPN-style head.

The head projects each of the 5 encoder features to a common width (1x1 conv-BN-ReLU), upsamples
them to stride 2 with the exact 2x bilinear of `layers`, sums them, fuses with a 3x3 conv-BN-ReLU,
classifies with a 1x1 conv and upsamples the logits 2x to the input size. Only `encode` matters to
the semantic loss; the head exists to train the encoder on labels (stage 0).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax

from borejax.models import layers
from borejax.models.layers import ConvBN, conv, relu
from borejax.models.mpvit import MPViT, encoder_config
from borejax.ops import PLAIN, Ops


class SegHead(nn.Module):
    num_classes: int
    width: int = 64
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, features: Sequence[jax.Array], train: bool = False) -> jax.Array:
        fused = None
        for i, feature in enumerate(features):  # strides 2, 4, 8, 16, 32
            y = ConvBN(self.width, 1, act=relu, ops=self.ops, name=f"lateral_{i}")(feature, train)
            for _ in range(i):
                y = layers.upsample2x_bilinear(y)
            fused = y if fused is None else fused + y
        y = ConvBN(self.width, 3, padding=1, act=relu, ops=self.ops, name="fuse")(fused, train)
        return layers.upsample2x_bilinear(conv(self.num_classes, 1, ops=self.ops, name="classifier")(y))


class SegNet(nn.Module):
    """x (B, H, W, 3) normalised → logits (B, H, W, num_classes); `encode` → the 5 features.
    `ops`: the op set its layers run (`borejax.ops`)."""

    num_classes: int
    encoder: str = "mpvit_tiny_mlp4"
    head_width: int = 64
    ops: Ops = PLAIN

    @nn.compact
    def _nets(self) -> tuple[MPViT, SegHead]:
        return (MPViT(encoder_config(self.encoder), self.ops, name="encoder"),
                SegHead(self.num_classes, self.head_width, self.ops, name="head"))

    def encode(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        layers.check_multiple_of_32(x, "SegNet")
        return self._nets()[0](x, train)

    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        return self._nets()[1](self.encode(x, train), train)
