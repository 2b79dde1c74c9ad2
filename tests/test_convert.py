"""borejax.convert and tools/convert_checkpoint.py: rules, errors, file formats, CLI round trips."""

import contextlib
import io
import pathlib
import subprocess
import sys
import types

import jax
import numpy as np
import pytest

from borejax import checkpoint, convert
from borejax.models import DepthNet, PoseNet
from tests.marks import slow

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLI = ROOT / "tools" / "convert_checkpoint.py"


def trees_equal(a, b):
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def run_script(*args):
    """tools/convert_checkpoint.py as a user runs it: one test keeps this, the script's smoke test."""
    return subprocess.run([sys.executable, str(CLI), *map(str, args)], capture_output=True, text=True, cwd=ROOT)


def run_cli(*args):
    """The script's main in-process, with the exit status and stderr that the script would give."""
    from borejax.tools import convert_checkpoint

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = convert_checkpoint.main([str(a) for a in args])
        except SystemExit as exc:  # as the interpreter reports it: a message goes to stderr, status 1
            code = exc.code
            if isinstance(code, str):
                print(code, file=err)
                code = 1
    return types.SimpleNamespace(returncode=code or 0, stderr=err.getvalue())


@pytest.fixture(scope="module")
def depth_sd(golden_depthnet):
    return golden_depthnet.state_dict


@pytest.fixture(scope="module")
def pose_sd(golden_posenet):
    return golden_posenet.state_dict


@pytest.fixture(scope="module")
def depth_vars(golden_depthnet):
    return golden_depthnet.variables


@pytest.fixture(scope="module")
def pose_vars(golden_posenet):
    return golden_posenet.variables


# --- rules and errors --------------------------------------------------------------------------


def test_layouts(pose_sd, pose_vars):
    kernel = pose_vars["params"]["encoder"]["encoder"]["conv1"]["kernel"]
    np.testing.assert_array_equal(kernel, np.transpose(pose_sd["encoder.encoder.conv1.weight"], (2, 3, 1, 0)))
    bn = pose_vars["batch_stats"]["encoder"]["encoder"]["layer2_0"]["downsample_1"]
    np.testing.assert_array_equal(bn["var"], pose_sd["encoder.encoder.layer2.0.downsample.1.running_var"])
    assert set(pose_vars) == {"params", "batch_stats"}


def test_linear_and_alias_handling(depth_sd, depth_vars):
    blk = "encoder.mhca_stages.1.mhca_blks.2"
    flax_blk = depth_vars["params"]["encoder"]["mhca_stages_1"]["mhca_blks_2"]
    np.testing.assert_array_equal(flax_blk["MHCA_layers_1"]["factoratt_crpe"]["qkv"]["kernel"],
                                  depth_sd[f"{blk}.MHCA_layers.1.factoratt_crpe.qkv.weight"].T)
    np.testing.assert_array_equal(flax_blk["crpe"]["conv_list_2"]["kernel"],
                                  np.transpose(depth_sd[f"{blk}.crpe.conv_list.2.weight"], (2, 3, 1, 0)))
    assert "globalattentions_4" not in depth_vars["params"]["decoder"]


def test_counters_dropped_and_torch_tensors_accepted(pose_sd, pose_vars):
    sd = dict(pose_sd)
    sd["encoder.encoder.bn1.num_batches_tracked"] = np.array(7)
    assert trees_equal(convert.from_torch(sd, "posenet"), pose_vars)
    torch = pytest.importorskip("torch")
    tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in pose_sd.items()}
    assert trees_equal(convert.from_torch(tensors, "posenet"), pose_vars)


def test_missing_key_is_an_error(pose_sd):
    sd = dict(pose_sd)
    del sd["decoder.convs_pose.1.bias"]
    with pytest.raises(convert.ConversionError, match=r"missing .*decoder/convs_pose_1/bias"):
        convert.from_torch(sd, "posenet")


def test_extra_key_is_an_error(pose_sd):
    sd = dict(pose_sd, **{"decoder.convs_pose.3.weight": np.zeros((6, 6, 1, 1), np.float32)})
    with pytest.raises(convert.ConversionError, match=r"unexpected key 'decoder\.convs_pose\.3\.weight'"):
        convert.from_torch(sd, "posenet")


def test_wrong_shape_names_key_and_both_shapes(pose_sd):
    sd = dict(pose_sd, **{"decoder.convs_pose.2.weight": np.zeros((7, 256, 1, 1), np.float32)})
    with pytest.raises(convert.ConversionError) as err:
        convert.from_torch(sd, "posenet")
    msg = str(err.value)
    assert "'decoder.convs_pose.2.weight'" in msg and "(7, 256, 1, 1)" in msg and "(6, 256, 1, 1)" in msg


def test_inconsistent_alias_is_an_error(depth_sd):
    key = "encoder.mhca_stages.0.mhca_blks.0.MHCA_layers.0.factoratt_crpe.crpe.conv_list.1.bias"
    sd = dict(depth_sd, **{key: depth_sd[key] + 1})
    with pytest.raises(convert.ConversionError, match=r"aliased key .*conv_list\.1\.bias.* differs"):
        convert.from_torch(sd, "depthnet")


def test_unknown_model_name(pose_sd):
    with pytest.raises(ValueError, match="unknown model 'resnet50'"):
        convert.from_torch(pose_sd, "resnet50")


# --- sources -----------------------------------------------------------------------------------


def test_npz_with_and_without_state_dict_prefix(tmp_path, golden, pose_sd, pose_vars):
    plain = tmp_path / "plain.npz"
    np.savez(plain, **pose_sd)
    assert trees_equal(convert.from_torch(convert.load_state_dict(plain), "posenet"), pose_vars)
    prefixed = tmp_path / "prefixed.npz"
    np.savez(prefixed, **{f"state_dict/{k}": v for k, v in pose_sd.items()}, input=np.zeros(3))
    assert convert.load_state_dict(prefixed).keys() == pose_sd.keys()
    (tmp_path / "x.h5").touch()
    with pytest.raises(ValueError, match=r"unknown checkpoint format '\.h5'"):
        convert.load_state_dict(tmp_path / "x.h5")
    with pytest.raises(FileNotFoundError, match="nothere.npz"):
        convert.load_state_dict(tmp_path / "nothere.npz")


def test_mpvit_imagenet_and_mmseg_sources(tmp_path, depth_sd, depth_vars):
    torch = pytest.importorskip("torch")
    encoder_sd = {k[len("encoder."):]: torch.from_numpy(v) for k, v in depth_sd.items() if k.startswith("encoder.")}
    imagenet = dict(encoder_sd, **{"cls_head.cls.weight": torch.zeros(1000, 216), "cls_head.cls.bias": torch.zeros(1000)})
    torch.save({"model": imagenet, "epoch": 300}, tmp_path / "mpvit_tiny.pth")
    mmseg = {f"backbone.{k}": v for k, v in encoder_sd.items()}
    mmseg["decode_head.conv_seg.weight"] = torch.zeros(150, 512, 1, 1)
    torch.save({"state_dict": mmseg, "meta": {"mmseg_version": "0.x"}}, tmp_path / "upernet.pth")
    expected = {c: depth_vars[c]["encoder"] for c in depth_vars}
    for name in ("mpvit_tiny.pth", "upernet.pth"):
        got = convert.from_torch(convert.load_state_dict(tmp_path / name), "mpvit_tiny")
        assert trees_equal(got, expected), name
    # The teacher has MLP ratio 4: a tiny (ratio 2) checkpoint does not fit it, and says so.
    with pytest.raises(convert.ConversionError, match=r"mlp\.fc1\.weight.*\(128, 64\).*\(256, 64\)"):
        convert.from_torch(convert.load_state_dict(tmp_path / "upernet.pth"), "segnet_encoder")


def test_torchvision_resnet18_as_posenet_encoder(pose_sd, pose_vars):
    rng = np.random.default_rng(0)
    tv = {k[len("encoder.encoder."):]: v for k, v in pose_sd.items() if k.startswith("encoder.encoder.")}
    tv["conv1.weight"] = rng.normal(size=(64, 3, 7, 7)).astype(np.float32)
    tv["layer1.0.bn1.num_batches_tracked"] = np.array(0)
    got = convert.from_torch(tv, "posenet_encoder")
    kernel = got["params"]["encoder"]["conv1"]["kernel"]
    assert kernel.shape == (7, 7, 6, 64)
    np.testing.assert_allclose(kernel[:, :, :3], np.transpose(tv["conv1.weight"], (2, 3, 1, 0)) / 2, rtol=1e-6)
    np.testing.assert_array_equal(kernel[:, :, 3:], kernel[:, :, :3])
    reference = pose_vars["params"]["encoder"]["encoder"]["layer4_1"]
    assert trees_equal(got["params"]["encoder"]["layer4_1"], reference)
    assert trees_equal(got["batch_stats"], {"encoder": pose_vars["batch_stats"]["encoder"]["encoder"]})


# --- CLI round trips ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def apply_small():
    """Jitted DepthNet / PoseNet at 64x64, shared by the round trips (one compile each)."""
    x = jax.random.normal(jax.random.PRNGKey(0), (1, 64, 64, 3))
    y = jax.random.normal(jax.random.PRNGKey(1), (1, 64, 64, 3))
    depth = jax.jit(lambda v: DepthNet().apply(v, x))
    pose = jax.jit(lambda v: PoseNet().apply(v, x, y))
    return depth, pose


def test_cli_npz_round_trip(tmp_path, depth_sd, depth_vars, apply_small):
    npz = tmp_path / "depthnet.npz"  # the golden layout: `state_dict/<key>` beside other arrays
    np.savez(npz, input=np.zeros((1, 3, 64, 64), np.float32), **{f"state_dict/{k}": v for k, v in depth_sd.items()})
    out = tmp_path / "ckpt"
    result = run_script("--input", npz, "--output", out)
    assert result.returncode == 0, result.stderr
    variables, metadata = checkpoint.load_variables(out)
    assert metadata["model"] == "depthnet" and metadata["encoder"] == "mpvit_tiny"
    assert trees_equal(variables, depth_vars)
    depth_fn, _ = apply_small
    np.testing.assert_array_equal(depth_fn(variables), depth_fn(depth_vars))


@slow()  # both networks through the CLI, compiled twice
def test_cli_lightning_ckpt_writes_both_nets(tmp_path, depth_sd, pose_sd, depth_vars, pose_vars, apply_small):
    torch = pytest.importorskip("torch")
    state = {f"depth_net.{k}": torch.from_numpy(v) for k, v in depth_sd.items()}
    state.update({f"pose_net.{k}": torch.from_numpy(v) for k, v in pose_sd.items()})
    state["depth_net.encoder.stem.0.bn.num_batches_tracked"] = torch.tensor(5)
    ckpt = tmp_path / "bore.ckpt"
    torch.save({"state_dict": state, "epoch": 3, "global_step": 1000}, ckpt)
    result = run_cli("--input", ckpt, "--output", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    depth_loaded, meta = checkpoint.load_variables(tmp_path / "out" / "depthnet")
    pose_loaded, pose_meta = checkpoint.load_variables(tmp_path / "out" / "posenet")
    assert meta["model"] == "depthnet" and pose_meta["model"] == "posenet"
    assert trees_equal(depth_loaded, depth_vars) and trees_equal(pose_loaded, pose_vars)
    _, pose_fn = apply_small
    np.testing.assert_array_equal(pose_fn(pose_loaded), pose_fn(pose_vars))
    # depth-only state dict (no prefix) from a .pth
    torch.save({k: torch.from_numpy(v) for k, v in depth_sd.items()}, tmp_path / "depth_only.pth")
    result = run_cli("--input", tmp_path / "depth_only.pth", "--output", tmp_path / "depth_only", "--model", "depthnet")
    assert result.returncode == 0, result.stderr
    assert trees_equal(checkpoint.load_variables(tmp_path / "depth_only")[0], depth_vars)
    # an explicit --model picks one net out of the Lightning checkpoint
    result = run_cli("--input", ckpt, "--output", tmp_path / "pose_only", "--model", "posenet")
    assert result.returncode == 0, result.stderr
    assert trees_equal(checkpoint.load_variables(tmp_path / "pose_only")[0], pose_vars)


def test_cli_errors_name_the_problem(tmp_path, pose_sd):
    result = run_cli("--input", tmp_path / "missing.ckpt", "--output", tmp_path / "o")
    assert result.returncode != 0 and "missing.ckpt" in result.stderr
    bad = tmp_path / "bad.npz"
    np.savez(bad, **{k: v for k, v in pose_sd.items() if "convs_pose.0" not in k})
    result = run_cli("--input", bad, "--output", tmp_path / "o", "--model", "posenet")
    assert result.returncode != 0 and "convs_pose_0" in result.stderr and not (tmp_path / "o").exists()
    other = tmp_path / "other.npz"
    np.savez(other, weight=np.zeros(3))
    result = run_cli("--input", other, "--output", tmp_path / "o")
    assert result.returncode != 0 and "--model" in result.stderr
