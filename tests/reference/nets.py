"""The official BoRe-Depth networks in plain PyTorch: DepthNet (MPViT + EFAF decoder) and PoseNet.

Written from the architecture that borejax reproduces (borejax/models), with the official
state_dict key names, so the official weights (and the golden fixtures in ../shared/golden) load
with `load_state_dict(strict=True)`. This is the reference that borejax's train-step benchmark
times: plain NCHW torch ops (grouped Conv2d for depthwise, Linear, LayerNorm, BatchNorm2d,
F.interpolate), trainable, torch only. tests/test_torchref_nets.py pins it to the fixtures.
The encoder takes an `EncoderConfig` with the fields of borejax's `MPViTConfig` (MPViT-tiny by
default, the size of the fixtures and the benchmark), so that it builds any of borejax's sizes.

Like borejax, the encoder has no DropPath: the benchmarked steps compute the same function.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# The same constants as borejax.models.layers (not imported: that would pull in jax).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

LN_EPS = 1e-6  # the LayerNorms of the MPViT blocks; BatchNorm2d keeps torch's eps 1e-5, momentum 0.1



@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """One MPViT size: the fields of borejax.models.MPViTConfig (not imported, as above), so
    `EncoderConfig(**dataclasses.asdict(borejax.models.encoder_config(name)))` builds borejax's `name`."""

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


MPVIT_TINY = EncoderConfig()  # DepthNet's encoder
MPVIT_TINY_MLP4 = EncoderConfig(mlp_ratio=4)  # the semantic teacher's
DECODER_CHANNELS = (16, 32, 64, 128, 256)  # fine → coarse
POSE_SCALE = 0.01


def normalize(img01: torch.Tensor) -> torch.Tensor:
    """[0, 1] RGB (B, 3, H, W) → ImageNet-normalised."""
    mean = img01.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = img01.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (img01 - mean) / std


def load_golden_state_dict(npz_path) -> dict[str, torch.Tensor]:
    """The `state_dict/<torch key>` entries of a golden fixture, as torch tensors."""
    with np.load(npz_path) as data:
        return {k[len("state_dict/"):]: torch.from_numpy(data[k])
                for k in data.files if k.startswith("state_dict/")}


# ---------------------------------------------------------------------------------------------
# MPViT encoder


def _normal_fan_out_(conv: nn.Conv2d) -> None:
    """MPViT's conv init: N(0, sqrt(2 / fan_out)), fan_out = k·k·out / groups."""
    fan_out = conv.kernel_size[0] * conv.kernel_size[1] * conv.out_channels // conv.groups
    nn.init.normal_(conv.weight, 0.0, math.sqrt(2.0 / fan_out))
    if conv.bias is not None:
        nn.init.zeros_(conv.bias)


class Conv2d_BN(nn.Module):
    """Conv (no bias) → BatchNorm → optional activation (`conv`, `bn`)."""

    def __init__(self, in_ch, out_ch, kernel_size=1, stride=1, pad=0, act_layer=None):
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, kernel_size, stride, pad, bias=False)
        self.bn = nn.BatchNorm2d(out_ch)
        self.act_layer = act_layer() if act_layer is not None else nn.Identity()
        _normal_fan_out_(self.conv)

    def forward(self, x):
        return self.act_layer(self.bn(self.conv(x)))


class DWConv2d_BN(nn.Module):
    """Depthwise 3x3 → pointwise 1x1 (both without bias) → BatchNorm → Hardswish."""

    def __init__(self, in_ch, out_ch, kernel_size=3, stride=1):
        super().__init__()
        self.dwconv = nn.Conv2d(in_ch, out_ch, kernel_size, stride, (kernel_size - 1) // 2, groups=out_ch, bias=False)
        self.pwconv = nn.Conv2d(out_ch, out_ch, 1, 1, 0, bias=False)
        self.bn = nn.BatchNorm2d(out_ch)
        self.act = nn.Hardswish()
        _normal_fan_out_(self.dwconv)
        _normal_fan_out_(self.pwconv)

    def forward(self, x):
        return self.act(self.bn(self.pwconv(self.dwconv(x))))


class DWCPatchEmbed(nn.Module):
    def __init__(self, in_chans, embed_dim, patch_size=3, stride=1):
        super().__init__()
        self.patch_conv = DWConv2d_BN(in_chans, embed_dim, patch_size, stride)

    def forward(self, x):
        return self.patch_conv(x)


class Patch_Embed_stage(nn.Module):
    """Chained patch embeddings, one per path; in BoRe-Depth's layout the first one always
    halves the resolution (the stem is at stride 2, stage 0 at stride 4)."""

    def __init__(self, embed_dim, num_path):
        super().__init__()
        self.patch_embeds = nn.ModuleList(
            [DWCPatchEmbed(embed_dim, embed_dim, 3, 2 if idx == 0 else 1) for idx in range(num_path)])

    def forward(self, x):
        outs = []
        for pe in self.patch_embeds:
            x = pe(x)
            outs.append(x)
        return outs


class ConvPosEnc(nn.Module):
    """Tokens + depthwise 3x3 conv of their image (CPVT-style position encoding)."""

    def __init__(self, dim, k=3):
        super().__init__()
        self.proj = nn.Conv2d(dim, dim, k, 1, k // 2, groups=dim)

    def forward(self, x, size):
        b, n, c = x.shape
        feat = x.transpose(1, 2).reshape(b, c, *size)
        return (self.proj(feat) + feat).flatten(2).transpose(1, 2)


class ConvRelPosEnc(nn.Module):
    """Depthwise convs over head splits of V (windows 3/5/7 over 2/3/3 heads), times Q."""

    def __init__(self, ch, h, window):
        super().__init__()
        self.conv_list = nn.ModuleList()
        self.channel_splits = []
        for win, split in window:
            self.conv_list.append(nn.Conv2d(split * ch, split * ch, win, padding=win // 2, groups=split * ch))
            self.channel_splits.append(split * ch)

    def forward(self, q, v, size):
        b, h, n, ch = q.shape
        # (B, h, N, Ch) → (B, h·Ch, H, W): channel index head·Ch + c
        v_img = v.transpose(-1, -2).reshape(b, h * ch, *size)
        parts = torch.split(v_img, self.channel_splits, dim=1)
        conv_v = torch.cat([conv(p) for conv, p in zip(self.conv_list, parts)], dim=1)
        return q * conv_v.reshape(b, h, ch, n).transpose(-1, -2)


class FactorAtt_ConvRelPosEnc(nn.Module):
    """Factorised attention head_dim^-0.5 · Q·(softmax_N(K)ᵀ·V) plus the conv relative position term."""

    def __init__(self, dim, num_heads, shared_crpe):
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)
        self.crpe = shared_crpe  # the encoder's module, registered here too (as in the official code)

    def forward(self, x, size):
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, h, N, Ch)
        k_softmax_t_v = k.softmax(dim=2).transpose(-1, -2) @ v  # (B, h, Ch, Ch): linear in N
        x = self.scale * (q @ k_softmax_t_v) + self.crpe(q, v, size)
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()  # exact (erf)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class MHCABlock(nn.Module):
    """Pre-LN layer on tokens: shared cpe, then x += attn(LN1 x), x += MLP(LN2 x)."""

    def __init__(self, dim, num_heads, mlp_ratio, shared_cpe, shared_crpe):
        super().__init__()
        self.cpe = shared_cpe
        self.crpe = shared_crpe
        self.factoratt_crpe = FactorAtt_ConvRelPosEnc(dim, num_heads, shared_crpe)
        self.mlp = Mlp(dim, dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)

    def forward(self, x, size):
        x = self.cpe(x, size)
        x = x + self.factoratt_crpe(self.norm1(x), size)
        return x + self.mlp(self.norm2(x))


class MHCAEncoder(nn.Module):
    """One path: its layers share one cpe and one crpe (so the state dict lists them under each
    layer's names too)."""

    def __init__(self, dim, num_layers, num_heads, mlp_ratio, crpe_window):
        super().__init__()
        self.cpe = ConvPosEnc(dim, 3)
        self.crpe = ConvRelPosEnc(dim // num_heads, num_heads, crpe_window)
        self.MHCA_layers = nn.ModuleList(
            [MHCABlock(dim, num_heads, mlp_ratio, self.cpe, self.crpe) for _ in range(num_layers)])

    def forward(self, x):
        b, c, h, w = x.shape
        x = x.flatten(2).transpose(1, 2)  # (B, N, C) tokens
        for layer in self.MHCA_layers:
            x = layer(x, (h, w))
        return x.transpose(1, 2).reshape(b, c, h, w)


class ResBlock(nn.Module):
    """`InvRes`: 1x1-BN-Hswish, dw3x3-BN-Hswish, 1x1-BN (no activation), + x."""

    def __init__(self, dim):
        super().__init__()
        self.conv1 = Conv2d_BN(dim, dim, act_layer=nn.Hardswish)
        self.dwconv = nn.Conv2d(dim, dim, 3, 1, 1, bias=False, groups=dim)
        self.norm = nn.BatchNorm2d(dim)
        self.act = nn.Hardswish()
        self.conv2 = Conv2d_BN(dim, dim)
        _normal_fan_out_(self.dwconv)

    def forward(self, x):
        feat = self.act(self.norm(self.dwconv(self.conv1(x))))
        return x + self.conv2(feat)


class MHCA_stage(nn.Module):
    def __init__(self, embed_dim, out_embed_dim, num_layers, num_heads, mlp_ratio, num_path, crpe_window):
        super().__init__()
        self.mhca_blks = nn.ModuleList(
            [MHCAEncoder(embed_dim, num_layers, num_heads, mlp_ratio, crpe_window) for _ in range(num_path)])
        self.InvRes = ResBlock(embed_dim)
        self.aggregate = Conv2d_BN(embed_dim * (num_path + 1), out_embed_dim, act_layer=nn.Hardswish)

    def forward(self, inputs):
        outs = [self.InvRes(inputs[0])]
        outs += [enc(x) for x, enc in zip(inputs, self.mhca_blks)]
        return self.aggregate(torch.cat(outs, dim=1))


class MPViT(nn.Module):
    """MPViT with BoRe-Depth's 5 outputs: the stem (stride 2), then stages 0..3 (strides 4..32),
    channels `config.feature_channels` ((64, 96, 176, 216, 216) for MPViT-tiny). MLP ratio 2
    for DepthNet's encoder (MPVIT_TINY), 4 for the semantic teacher (MPVIT_TINY_MLP4)."""

    def __init__(self, config: EncoderConfig = MPVIT_TINY):
        super().__init__()
        self.config = cfg = config
        dims, n = cfg.embed_dims, len(cfg.embed_dims)
        self.stem = nn.Sequential(
            Conv2d_BN(3, dims[0] // 2, 3, 2, 1, act_layer=nn.Hardswish),
            Conv2d_BN(dims[0] // 2, dims[0], 3, 1, 1, act_layer=nn.Hardswish),
        )
        self.patch_embed_stages = nn.ModuleList([Patch_Embed_stage(dims[i], cfg.num_path[i]) for i in range(n)])
        self.mhca_stages = nn.ModuleList([
            MHCA_stage(dims[i], dims[min(i + 1, n - 1)], cfg.num_layers[i], cfg.num_heads, cfg.mlp_ratio,
                       cfg.num_path[i], cfg.crpe_window)
            for i in range(n)])
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, x) -> list[torch.Tensor]:
        x = self.stem(x)
        outs = [x]
        for embed, stage in zip(self.patch_embed_stages, self.mhca_stages):
            x = stage(embed(x))
            outs.append(x)
        return outs


# ---------------------------------------------------------------------------------------------
# EFAF depth decoder


class Conv3x3(nn.Module):
    """Reflection pad 1, then a VALID 3x3 conv."""

    def __init__(self, in_ch, out_ch):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_ch, out_ch, 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 + ELU (the fusion conv `upconvs3.N`)."""

    def __init__(self, in_ch, out_ch):
        super().__init__()
        self.conv = Conv3x3(in_ch, out_ch)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


class Conv1x1Block(nn.Module):
    """1x1 conv + ELU (`deconvs.N`)."""

    def __init__(self, in_ch, out_ch):
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, 1)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x):
        return self.nonlin(self.conv(x))


class LocalAttention(nn.Module):
    """Spatial Channel Enhancement: x + 1x1(GELU(1x1(dw3x3, channel multiplier 2, zero pad (x))))."""

    def __init__(self, ch):
        super().__init__()
        self.conv_0 = nn.Sequential(nn.Conv2d(ch, 2 * ch, 3, 1, 1, groups=ch), nn.Conv2d(2 * ch, 2 * ch, 1))
        self.act = nn.GELU()
        self.conv_1 = nn.Conv2d(2 * ch, ch, 1)

    def forward(self, x):
        return x + self.conv_1(self.act(self.conv_0(x)))


class DepthDecoder(nn.Module):
    """5 encoder features (strides 2..32) → depth (B, 1, H, W) at input resolution.

    List index `cnt` = 0..4 works at encoder scale 4 - cnt; `globalattentions[cnt]` enhances the
    skip `features[3 - cnt]`. The fifth `globalattentions` (on the last stage's channels) is built,
    as in the official code, but never used.
    """

    def __init__(self, num_ch_enc=MPVIT_TINY.feature_channels, num_ch_dec=DECODER_CHANNELS):
        super().__init__()
        self.globalattentions = nn.ModuleList([LocalAttention(num_ch_enc[3 - cnt]) for cnt in range(5)])
        self.deconvs = nn.ModuleList()
        self.localattentions = nn.ModuleList()
        self.upconvs3 = nn.ModuleList()
        for cnt in range(5):
            i = 4 - cnt
            c_in = num_ch_enc[-1] if cnt == 0 else num_ch_dec[i + 1]
            self.deconvs.append(Conv1x1Block(c_in, num_ch_dec[i]))
            self.localattentions.append(LocalAttention(num_ch_dec[i]))
            c_cat = num_ch_dec[i] + (num_ch_enc[i - 1] if cnt < 4 else 0)
            self.upconvs3.append(ConvBlock(c_cat, num_ch_dec[i]))
        self.dispconvs = nn.ModuleList([Conv3x3(num_ch_dec[0], 1)])

    def forward(self, features, return_logits: bool = False):
        x = features[4]
        for cnt in range(5):
            x = self.deconvs[cnt](x)
            x = self.localattentions[cnt](F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False))
            if cnt < 4:
                x = torch.cat([x, self.globalattentions[cnt](features[3 - cnt])], dim=1)
            x = self.upconvs3[cnt](x)
        logits = self.dispconvs[0](x)
        if return_logits:
            return logits
        return 1.0 / (10.0 * torch.sigmoid(logits) + 0.01)  # depth in (1/10.01, 100)


class DepthNet(nn.Module):
    """x (B, 3, H, W) ImageNet-normalised, H and W multiples of 32 → depth (B, 1, H, W);
    `encoder`: the MPViT size."""

    def __init__(self, encoder: EncoderConfig = MPVIT_TINY):
        super().__init__()
        self.encoder = MPViT(encoder)
        self.decoder = DepthDecoder(encoder.feature_channels)

    def forward(self, x, return_features: bool = False):
        features = self.encoder(x)
        depth = self.decoder(features)
        return (depth, features) if return_features else depth


# ---------------------------------------------------------------------------------------------
# PoseNet: ResNet18 on two stacked frames + the SC-Depth pose head


class BasicBlock(nn.Module):
    def __init__(self, in_ch, out_ch, stride=1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + identity)


class ResNet18(nn.Module):
    """torchvision's ResNet18 layout (`conv1`, `bn1`, `layerK.B`, `fc`) with `in_ch` input channels.
    `fc` is unused here but kept so that the official state dict loads strictly."""

    def __init__(self, in_ch: int = 6):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths, c = (64, 128, 256, 512), 64
        for k, w in enumerate(widths, start=1):
            stride = 1 if k == 1 else 2
            setattr(self, f"layer{k}", nn.Sequential(BasicBlock(c, w, stride), BasicBlock(w, w)))
            c = w
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, 1000)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)


class ResnetEncoder(nn.Module):
    """The SC-Depth wrapper (keys `encoder.*`): the input is used as given (no normalisation
    inside); returns the 5 feature maps (strides 2, 4, 8, 16, 32)."""

    num_ch_enc = (64, 64, 128, 256, 512)

    def __init__(self, num_input_images: int = 2):
        super().__init__()
        self.encoder = ResNet18(3 * num_input_images)

    def forward(self, x) -> list[torch.Tensor]:
        e = self.encoder
        x = e.relu(e.bn1(e.conv1(x)))
        features = [x]
        x = e.layer1(e.maxpool(x))
        features.append(x)
        for layer in (e.layer2, e.layer3, e.layer4):
            x = layer(x)
            features.append(x)
        return features


class PoseDecoder(nn.Module):
    """1x1 squeeze to 256 + ReLU, two 3x3 + ReLU, 1x1 to 6; pose = 0.01 · spatial mean."""

    def __init__(self, in_ch: int = 512):
        super().__init__()
        self.conv_squeeze = nn.Conv2d(in_ch, 256, 1)
        self.convs_pose = nn.ModuleList([
            nn.Conv2d(256, 256, 3, 1, 1), nn.Conv2d(256, 256, 3, 1, 1), nn.Conv2d(256, 6, 1)])
        self.relu = nn.ReLU()

    def forward(self, feature, return_map: bool = False):
        """`feature`: the last encoder map (B, 512, h, w) → pose (B, 6), or the (B, 6, h, w) map."""
        out = self.relu(self.conv_squeeze(feature))
        out = self.relu(self.convs_pose[0](out))
        out = self.relu(self.convs_pose[1](out))
        out = self.convs_pose[2](out)
        if return_map:
            return out
        return POSE_SCALE * out.mean(3).mean(2).view(-1, 6)


class PoseNet(nn.Module):
    """(img1, img2), each (B, 3, H, W) normalised → pose (B, 6) = (tx, ty, tz, rx, ry, rz), img1→img2."""

    def __init__(self):
        super().__init__()
        self.encoder = ResnetEncoder(2)
        self.decoder = PoseDecoder(self.encoder.num_ch_enc[-1])

    def forward(self, img1, img2):
        return self.decoder(self.encoder(torch.cat([img1, img2], dim=1))[-1])
