"""MPViT encoder with BoRe-Depth's 5-output layout (stem at stride 2, then 4 stages at 4..32).

Sub-module names follow the PyTorch key path (`stem.0.conv` → `stem_0/conv`), so that the converter
maps keys by one generic rule. The `cpe` and `crpe` of an MHCA encoder are shared by its layers, as
in the official code: the state dict lists them under several names, borejax stores them once.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from borejax.models import layers
from borejax.models.layers import ConvBN, batch_norm, conv, hardswish
from borejax.ops import PLAIN, Ops


@dataclasses.dataclass(frozen=True)
class MPViTConfig:
    """One MPViT size. `mlp_ratio` is a field so the MLP-ratio-4 teacher is one line."""

    num_path: tuple[int, ...] = (2, 3, 3, 3)
    num_layers: tuple[int, ...] = (1, 2, 4, 1)
    embed_dims: tuple[int, ...] = (64, 96, 176, 216)
    mlp_ratio: int = 2
    num_heads: int = 8
    # window size → number of heads using it, for the convolutional relative position encoding
    crpe_window: tuple[tuple[int, int], ...] = ((3, 2), (5, 3), (7, 3))

    @property
    def feature_channels(self) -> tuple[int, ...]:
        """Channels of the 5 outputs: stem, then stages 0..3 (the last stage keeps its width)."""
        d = self.embed_dims
        return (d[0], d[1], d[2], d[3], d[3])


ENCODER_CONFIGS: dict[str, MPViTConfig] = {
    "mpvit_tiny": MPViTConfig(),
    "mpvit_xsmall": MPViTConfig(embed_dims=(64, 128, 192, 256), mlp_ratio=4),
    "mpvit_small": MPViTConfig(num_layers=(1, 3, 6, 3), embed_dims=(64, 128, 216, 288), mlp_ratio=4),
    "mpvit_base": MPViTConfig(num_layers=(1, 3, 8, 3), embed_dims=(128, 224, 368, 480), mlp_ratio=4),
    # The semantic teacher of the official code: MPViT-tiny with MLP ratio 4 (same channels).
    "mpvit_tiny_mlp4": MPViTConfig(mlp_ratio=4),
    # Not a published size: the same architecture at a fraction of the width and depth, so that
    # configs/smoke.py and the trainer tests compile in seconds on a CPU.
    "mpvit_micro": MPViTConfig(num_path=(1, 1, 1, 1), num_layers=(1, 1, 1, 1), embed_dims=(16, 24, 32, 32)),
}


def encoder_config(name: str) -> MPViTConfig:
    try:
        return ENCODER_CONFIGS[name]
    except KeyError:
        raise ValueError(f"unknown encoder {name!r}; expected one of {sorted(ENCODER_CONFIGS)}") from None


class DWConvBN(nn.Module):
    """Depthwise 3x3 (no bias) → pointwise 1x1 (no bias) → BN → Hardswish (`dwconv`, `pwconv`, `bn`)."""

    features: int
    stride: int = 1
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = conv(self.features, 3, stride=self.stride, groups=x.shape[-1], use_bias=False, ops=self.ops,
                 name="dwconv")(x)
        x = conv(self.features, 1, use_bias=False, ops=self.ops, name="pwconv")(x)
        x = batch_norm(train, name="bn", ops=self.ops)(x)
        return hardswish(x)


class DWCPatchEmbed(nn.Module):
    features: int
    stride: int = 1
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        return DWConvBN(self.features, self.stride, self.ops, name="patch_conv")(x, train)


class PatchEmbedStage(nn.Module):
    """Chained patch embeddings, one per path; the first one halves the resolution."""

    features: int
    num_path: int
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        outs = []
        for idx in range(self.num_path):
            x = DWCPatchEmbed(self.features, 2 if idx == 0 else 1, self.ops, name=f"patch_embeds_{idx}")(x, train)
            outs.append(x)
        return outs


class ConvPosEnc(nn.Module):
    """x + depthwise 3x3 conv of x (CPVT-style position encoding)."""

    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return x + conv(x.shape[-1], 3, groups=x.shape[-1], ops=self.ops, name="proj")(x)


class ConvRelPosEnc(nn.Module):
    """Depthwise convs over head splits of V (windows 3/5/7 over 2/3/3 heads), times Q
    (`conv_list_K`, one per window; `Ops.split_depthwise` runs them)."""

    num_heads: int
    window: tuple[tuple[int, int], ...]
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, q: jax.Array, v: jax.Array) -> jax.Array:
        # q, v: (B, H, W, C) with channel index head·Ch + c, as the official rearrange.
        ch = v.shape[-1] // self.num_heads
        kernels, biases = zip(*(layers.ConvParams(split * ch, win, name=f"conv_list_{k}")()
                                for k, (win, split) in enumerate(self.window)))
        return q * self.ops.split_depthwise(v, kernels, biases)


def _head_block_mask(channels: int, heads: int, scale: float) -> jax.Array:
    """(C, C) constant: `scale` where row and column are in the same head, else 0."""
    head = jnp.arange(channels) // (channels // heads)
    return jnp.where(head[:, None] == head[None, :], jnp.float32(scale), jnp.float32(0))


class FactorAttConvRelPosEnc(nn.Module):
    """Factorised attention Q·(softmax_N(K)ᵀ·V)·head_dim^-0.5 plus the conv relative position term.

    The per-head products are written over all C channels at once, with the cross-head entries
    of softmax(K)ᵀ·V zeroed by a constant mask: the same sums (the masked terms are exact zeros),
    but no (heads, tokens) transposes, so the exported graph is two plain MatMuls per layer.
    """

    num_heads: int
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, crpe: nn.Module) -> jax.Array:
        b, h, w, c = x.shape
        qkv = layers.Dense(3 * c, ops=self.ops, name="qkv")(x)
        # Channel order of qkv is (q/k/v, head, c): three contiguous thirds.
        q, k, v = jnp.split(qkv.reshape(b, h * w, 3 * c), 3, axis=-1)  # (B, N, C) each
        k_softmax = jax.nn.softmax(k, axis=1)  # over all tokens, per channel
        k_t_v = jnp.einsum("bnk,bnv->bkv", k_softmax, v)
        k_t_v = k_t_v * _head_block_mask(c, self.num_heads, (c // self.num_heads) ** -0.5)
        factor_att = jnp.einsum("bnk,bkv->bnv", q, k_t_v)
        image = (b, h, w, c)
        out = factor_att.reshape(image) + crpe(q.reshape(image), v.reshape(image))
        return layers.Dense(c, ops=self.ops, name="proj")(out)


class Mlp(nn.Module):
    hidden: int
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = layers.gelu(layers.Dense(self.hidden, ops=self.ops, name="fc1")(x))
        return layers.Dense(x.shape[-1], ops=self.ops, name="fc2")(y)


def layer_norm(name: str) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=layers.LN_EPS, use_fast_variance=False, name=name)


class MHCABlock(nn.Module):
    """Pre-LN transformer layer: x += attn(LN1(x)); x += MLP(LN2(x)). The shared cpe runs first."""

    num_heads: int
    mlp_ratio: int
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, cpe: nn.Module, crpe: nn.Module) -> jax.Array:
        x = cpe(x)
        x = x + FactorAttConvRelPosEnc(self.num_heads, self.ops, name="factoratt_crpe")(layer_norm("norm1")(x), crpe)
        return x + Mlp(x.shape[-1] * self.mlp_ratio, self.ops, name="mlp")(layer_norm("norm2")(x))


class MHCAEncoder(nn.Module):
    num_layers: int
    num_heads: int
    mlp_ratio: int
    crpe_window: tuple[tuple[int, int], ...]
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cpe = ConvPosEnc(self.ops, name="cpe")
        crpe = ConvRelPosEnc(self.num_heads, self.crpe_window, self.ops, name="crpe")
        for idx in range(self.num_layers):
            x = MHCABlock(self.num_heads, self.mlp_ratio, self.ops, name=f"MHCA_layers_{idx}")(x, cpe, crpe)
        return x


class ResBlock(nn.Module):
    """The stage's inverted-residual conv path (`InvRes`): 1x1-BN-Hswish, dw3x3-BN-Hswish, 1x1-BN, + x."""

    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        c = x.shape[-1]
        feat = ConvBN(c, act=hardswish, ops=self.ops, name="conv1")(x, train)
        feat = conv(c, 3, groups=c, use_bias=False, ops=self.ops, name="dwconv")(feat)
        feat = hardswish(batch_norm(train, name="norm", ops=self.ops)(feat))
        feat = ConvBN(c, ops=self.ops, name="conv2")(feat, train)
        return x + feat


class MHCAStage(nn.Module):
    out_features: int
    num_layers: int
    num_heads: int
    mlp_ratio: int
    num_path: int
    crpe_window: tuple[tuple[int, int], ...]
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, inputs: Sequence[jax.Array], train: bool = False) -> jax.Array:
        outs = [ResBlock(self.ops, name="InvRes")(inputs[0], train)]
        for idx, x in enumerate(inputs):
            outs.append(MHCAEncoder(self.num_layers, self.num_heads, self.mlp_ratio, self.crpe_window, self.ops,
                                    name=f"mhca_blks_{idx}")(x))
        return ConvBN(self.out_features, act=hardswish, ops=self.ops, name="aggregate")(jnp.concatenate(outs, -1),
                                                                                         train)


class MPViT(nn.Module):
    """MPViT returning 5 NHWC features at strides 2, 4, 8, 16, 32 (channels `config.feature_channels`).
    `ops`: the op set its layers run (`borejax.ops`)."""

    config: MPViTConfig = MPViTConfig()
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        layers.check_multiple_of_32(x, "MPViT")
        cfg, ops = self.config, self.ops
        dims = cfg.embed_dims
        x = ConvBN(dims[0] // 2, 3, stride=2, padding=1, act=hardswish, ops=ops, name="stem_0")(x, train)
        x = ConvBN(dims[0], 3, stride=1, padding=1, act=hardswish, ops=ops, name="stem_1")(x, train)
        features = [x]
        n = len(dims)
        for i in range(n):
            att_inputs = PatchEmbedStage(dims[i], cfg.num_path[i], ops, name=f"patch_embed_stages_{i}")(x, train)
            x = MHCAStage(dims[min(i + 1, n - 1)], cfg.num_layers[i], cfg.num_heads, cfg.mlp_ratio,
                          cfg.num_path[i], cfg.crpe_window, ops, name=f"mhca_stages_{i}")(att_inputs, train)
            features.append(x)
        return features
