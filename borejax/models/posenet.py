"""PoseNet: ResNet18 on the two frames stacked along channels, then the SC-Depth pose head."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from borejax.models import layers
from borejax.models.layers import batch_norm, conv, relu
from borejax.ops import PLAIN, Ops

POSE_SCALE = 0.01  # the head's output is scaled down so initial poses are near identity


class BasicBlock(nn.Module):
    features: int
    stride: int = 1
    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        ops = self.ops
        identity = x
        y = conv(self.features, 3, stride=self.stride, use_bias=False, ops=ops, name="conv1")(x)
        y = relu(batch_norm(train, name="bn1", ops=ops)(y))
        y = conv(self.features, 3, use_bias=False, ops=ops, name="conv2")(y)
        y = batch_norm(train, name="bn2", ops=ops)(y)
        if self.stride != 1 or x.shape[-1] != self.features:
            identity = conv(self.features, 1, stride=self.stride, use_bias=False, ops=ops, name="downsample_0")(x)
            identity = batch_norm(train, name="downsample_1", ops=ops)(identity)
        return relu(y + identity)


class ResNet18(nn.Module):
    """torchvision's ResNet18 trunk (names `conv1`, `bn1`, `layerK_B`); returns the 5 feature maps."""

    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        ops = self.ops
        x = conv(64, 7, stride=2, use_bias=False, ops=ops, name="conv1")(x)
        x = relu(batch_norm(train, name="bn1", ops=ops)(x))
        features = [x]
        x = ops.max_pool(x)
        for k, (width, stride) in enumerate(((64, 1), (128, 2), (256, 2), (512, 2)), start=1):
            x = BasicBlock(width, stride, ops, name=f"layer{k}_0")(x, train)
            x = BasicBlock(width, 1, ops, name=f"layer{k}_1")(x, train)
            features.append(x)
        return features


class ResnetEncoder(nn.Module):
    """The PyTorch `ResnetEncoder` wrapper (key prefix `encoder.encoder.`); input is used as given."""

    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        return ResNet18(self.ops, name="encoder")(x, train)


class PoseDecoder(nn.Module):
    """1x1 squeeze to 256 + ReLU, two 3x3 + ReLU, 1x1 to 6; returns the (B, h, w, 6) map."""

    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, feature: jax.Array) -> jax.Array:
        ops = self.ops
        x = relu(conv(256, 1, ops=ops, name="conv_squeeze")(feature))
        x = relu(conv(256, 3, ops=ops, name="convs_pose_0")(x))
        x = relu(conv(256, 3, ops=ops, name="convs_pose_1")(x))
        return conv(6, 1, ops=ops, name="convs_pose_2")(x)


class PoseNet(nn.Module):
    """(img_tgt, img_ref), each (B, H, W, 3) normalised → pose (B, 6) = (tx, ty, tz, rx, ry, rz),
    target→reference. `ops`: the op set its layers run (`borejax.ops`)."""

    ops: Ops = PLAIN

    @nn.compact
    def __call__(self, img_tgt: jax.Array, img_ref: jax.Array, train: bool = False) -> jax.Array:
        layers.check_multiple_of_32(img_tgt, "PoseNet")
        if img_ref.shape != img_tgt.shape:
            raise ValueError(f"PoseNet: img_tgt {tuple(img_tgt.shape)} and img_ref {tuple(img_ref.shape)} differ")
        x = jnp.concatenate([img_tgt, img_ref], axis=-1)
        feature = ResnetEncoder(self.ops, name="encoder")(x, train)[-1]
        pose_map = PoseDecoder(self.ops, name="decoder")(feature)
        return POSE_SCALE * jnp.mean(pose_map, axis=(1, 2))
