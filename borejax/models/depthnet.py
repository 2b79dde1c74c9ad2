"""DepthNet: MPViT encoder + EFAF decoder → depth."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax

from borejax.models import layers
from borejax.models.efaf import EFAFDecoder, depth_from_logits
from borejax.models.mpvit import MPViT, encoder_config
from borejax.ops import PLAIN, Ops


class DepthNet(nn.Module):
    """x (B, H, W, 3) ImageNet-normalised, H and W multiples of 32 → depth (B, H, W, 1).

    Variables: `params/encoder/...` (MPViT) and `params/decoder/...` (EFAF), `batch_stats/encoder/...`.
    `ops` is the op set the layers run (`borejax.ops`: `PLAIN` for export and GPUs, `CPU` for
    fast CPU training); the variables and values are the same either way.
    """

    encoder: str = "mpvit_tiny"
    ops: Ops = PLAIN

    @nn.compact
    def _nets(self) -> tuple[MPViT, EFAFDecoder]:
        # One compact method owns both sub-networks, so that encode / decode / __call__ share them
        # and the field `encoder` (a config name) can coexist with the sub-module named "encoder".
        return MPViT(encoder_config(self.encoder), self.ops, name="encoder"), EFAFDecoder(ops=self.ops, name="decoder")

    def encode(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        """The 5 encoder features (strides 2, 4, 8, 16, 32), NHWC."""
        layers.check_multiple_of_32(x, "DepthNet")
        return self._nets()[0](x, train)

    def decode(self, features: Sequence[jax.Array], train: bool = False) -> jax.Array:
        """Disparity logits (B, H, W, 1), before the sigmoid."""
        return self._nets()[1](features, train)

    def __call__(self, x: jax.Array, train: bool = False, return_features: bool = False):
        features = self.encode(x, train)
        depth = depth_from_logits(self.decode(features, train))
        return (depth, features) if return_features else depth
