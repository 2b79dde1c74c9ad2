"""tests.reference.nets (the official networks in plain PyTorch) against the golden fixtures."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from borejax.models import ENCODER_CONFIGS, MPViTConfig, encoder_config, layers
from tests.reference import nets
from tests.conftest import GOLDEN_DIR, load_golden

DEPTH_FIXTURE = "depthnet_tiny_256x320.npz"
POSE_FIXTURE = "posenet_r18_256x320.npz"

# A few times the float32-vs-float64 spread of the golden README's accuracy table.
FEATURE_RTOL = 1e-5
LOGITS_RTOL = 1e-5
DEPTH_RTOL = 1e-6
POSE_RTOL = 1e-6


def _state_dict(golden: dict) -> dict[str, torch.Tensor]:
    return {k[len("state_dict/"):]: torch.from_numpy(v) for k, v in golden.items() if k.startswith("state_dict/")}


def _rel_err(got: torch.Tensor, want: np.ndarray) -> float:
    """max |got - want| / max |want|"""
    assert tuple(got.shape) == want.shape
    return float(np.abs(got.detach().numpy() - want).max() / np.abs(want).max())


def _n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())  # shared parameters once


@pytest.fixture(scope="module")
def depth_golden():
    return load_golden(DEPTH_FIXTURE)


@pytest.fixture(scope="module")
def pose_golden():
    return load_golden(POSE_FIXTURE)


def test_normalize_constants_match_borejax():
    assert nets.IMAGENET_MEAN == layers.IMAGENET_MEAN and nets.IMAGENET_STD == layers.IMAGENET_STD
    img = torch.rand(2, 3, 4, 5)
    want = np.asarray(layers.normalize_image(img.permute(0, 2, 3, 1).numpy())).transpose(0, 3, 1, 2)
    np.testing.assert_allclose(nets.normalize(img).numpy(), want, rtol=1e-6, atol=1e-6)


def test_encoder_configs_are_borejax_sizes():
    """The reference's encoder config has borejax's fields, so it builds every borejax size; its
    defaults are borejax's MPViT-tiny and teacher."""
    assert [f.name for f in dataclasses.fields(nets.EncoderConfig)] == [f.name for f in dataclasses.fields(MPViTConfig)]
    assert dataclasses.asdict(nets.MPVIT_TINY) == dataclasses.asdict(encoder_config("mpvit_tiny"))
    assert dataclasses.asdict(nets.MPVIT_TINY_MLP4) == dataclasses.asdict(encoder_config("mpvit_tiny_mlp4"))
    for name, cfg in ENCODER_CONFIGS.items():
        assert nets.EncoderConfig(**dataclasses.asdict(cfg)).feature_channels == cfg.feature_channels, name


def test_load_golden_state_dict(depth_golden):
    sd = nets.load_golden_state_dict(GOLDEN_DIR / DEPTH_FIXTURE)
    assert len(sd) == 924
    key = "decoder.dispconvs.0.conv.weight"
    np.testing.assert_array_equal(sd[key].numpy(), depth_golden["state_dict/" + key])


def test_depthnet_matches_golden(depth_golden):
    model = nets.DepthNet().eval()
    sd = _state_dict(depth_golden)
    # The full key set, aliases included, loads strictly.
    assert set(sd) == {k for k in model.state_dict() if not k.endswith("num_batches_tracked")}
    model.load_state_dict(sd, strict=True)

    # Aliased names are one shared tensor, as in the official code.
    own = model.state_dict()
    groups = json.loads(str(depth_golden["meta_json"]))["alias_groups"]
    assert len(groups) == 88
    for group in groups:
        assert len({own[k].data_ptr() for k in group}) == 1, group

    assert _n_params(model) == int(depth_golden["n_params_depthnet"])
    assert _n_params(model.encoder) == int(depth_golden["n_params_encoder"])
    assert _n_params(model.decoder) == int(depth_golden["n_params_decoder"])

    with torch.no_grad():
        depth, feats = model(torch.from_numpy(depth_golden["input"]), return_features=True)
        logits = model.decoder(feats, return_logits=True)
    assert len(feats) == 5
    for i, f in enumerate(feats):
        assert _rel_err(f, depth_golden[f"enc_feat_{i}"]) <= FEATURE_RTOL, i
    assert _rel_err(logits, depth_golden["disp_logits"]) <= LOGITS_RTOL
    assert _rel_err(depth, depth_golden["depth"]) <= DEPTH_RTOL

    # The decoder alone, from the stored features.
    with torch.no_grad():
        stored = [torch.from_numpy(depth_golden[f"enc_feat_{i}"]) for i in range(5)]
        assert _rel_err(model.decoder(stored, return_logits=True), depth_golden["disp_logits"]) <= LOGITS_RTOL


def test_posenet_matches_golden(pose_golden):
    model = nets.PoseNet().eval()
    model.load_state_dict(_state_dict(pose_golden), strict=True)
    assert _n_params(model) == int(pose_golden["n_params_posenet"])
    assert _n_params(model.encoder) == int(pose_golden["n_params_encoder"])
    assert _n_params(model.encoder.encoder.fc) == int(pose_golden["n_params_unused_fc"])

    img1, img2 = torch.from_numpy(pose_golden["input_img1"]), torch.from_numpy(pose_golden["input_img2"])
    with torch.no_grad():
        feat = model.encoder(torch.cat([img1, img2], dim=1))[-1]
        pose_map = model.decoder(feat, return_map=True)
        pose = model(img1, img2)
    assert _rel_err(feat, pose_golden["enc_feat_4"]) <= FEATURE_RTOL
    assert _rel_err(pose_map, pose_golden["pose_conv_out"]) <= LOGITS_RTOL
    assert _rel_err(pose, pose_golden["pose"]) <= POSE_RTOL


UNUSED = ("decoder.globalattentions.4.", "encoder.encoder.fc.")


def _bn_stats(model: torch.nn.Module) -> list[torch.Tensor]:
    return [m.running_mean.clone() for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]


@pytest.mark.parametrize("net", ["depth", "pose"])
def test_networks_train(net):
    torch.manual_seed(0)
    model = nets.DepthNet() if net == "depth" else nets.PoseNet()
    model.train()
    x = torch.randn(2, 3, 64, 96)
    before = _bn_stats(model)
    out = model(x) if net == "depth" else model(x, torch.randn(2, 3, 64, 96))
    assert out.shape == ((2, 1, 64, 96) if net == "depth" else (2, 6))
    out.square().mean().backward()
    for name, p in model.named_parameters():
        if name.startswith(UNUSED):
            assert p.grad is None, name
        else:
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
    after = _bn_stats(model)
    assert len(after) == (29 if net == "depth" else 20)
    assert all(not torch.equal(a, b) for a, b in zip(before, after))


def test_teacher_mpvit_mlp4():
    teacher = nets.MPViT(nets.MPVIT_TINY_MLP4).eval()
    fc1 = teacher.mhca_stages[1].mhca_blks[0].MHCA_layers[0].mlp.fc1
    assert tuple(fc1.weight.shape) == (4 * 96, 96)
    # MLP ratio 4 instead of 2: 2·C·(2C) more weights and 2C more biases per layer (paths × layers).
    dims, paths, nlayers = (64, 96, 176, 216), (2, 3, 3, 3), (1, 2, 4, 1)
    extra = sum(p * n * (4 * c * c + 2 * c) for c, p, n in zip(dims, paths, nlayers))
    assert _n_params(teacher) == 5_626_736 + extra  # the golden n_params_encoder of MLP ratio 2
    with torch.no_grad():
        feats = teacher(torch.randn(1, 3, 64, 96))
    assert [tuple(f.shape) for f in feats] == [
        (1, 64, 32, 48), (1, 96, 16, 24), (1, 176, 8, 12), (1, 216, 4, 6), (1, 216, 2, 3)]
