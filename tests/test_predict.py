"""borejax.predict and borejax_deploy: one preparation of a frame, one predictor interface over a
checkpoint (JAX) and its ONNX export, and the board package installed without JAX on Python 3.10.

The micro checkpoint (tests/conftest.py) at infer's test size, 64x96; one dynamic-batch export of
it for the module (tools/export_onnx.py's main).
"""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys

import cv2
import numpy as np
import onnxruntime
import pytest

import borejax_deploy
from borejax import checkpoint, infer
from borejax.data import transforms
from borejax.export import onnx as bx_onnx
from borejax.predict import DepthEstimator
from borejax_deploy import estimator as deploy_estimator
from borejax_deploy import prepare
from tests.marks import slow
from tests.test_infer import H, W, _rgb

REPO = pathlib.Path(__file__).resolve().parents[1]
RTOL = 1e-4  # the export's parity bound (borejax.export.onnx.export_depthnet's rtol)


# ---------------------------------------------------------------------------------------------
# the preparation: one body, the values infer wrote before


def test_one_body_for_the_preparation():
    """infer, the data transforms and the estimator call the same functions."""
    assert infer.input_box is prepare.input_box and infer.network_input is prepare.network_input
    assert transforms.resize is prepare.resize and transforms.centre_crop_box is prepare.centre_crop_box
    assert transforms.crop_intrinsics is prepare.crop_intrinsics
    assert infer.backproject is deploy_estimator.backproject is borejax_deploy.backproject


@pytest.mark.parametrize("shape, crop, box", [
    ((70, 100, 3), False, (0, 0, 70, 100)),    # shrink: area averaging
    ((48, 64, 3), False, (0, 0, 48, 64)),      # enlarge: bilinear
    ((90, 120, 3), True, (5, 0, 80, 120)),     # taller than 2:3: rows cut
    ((60, 150, 3), True, (0, 30, 60, 90)),     # wider: columns cut
])
def test_prepare_is_the_crop_and_resize_infer_did(shape, crop, box):
    img = _rgb(*shape[:2], seed=shape[0])
    assert prepare.input_box(img, H, W, crop) == box
    y0, x0, h, w = box
    window = img[y0:y0 + h, x0:x0 + w]
    interp = cv2.INTER_AREA if (H <= h and W <= w) else cv2.INTER_LINEAR
    expected = cv2.resize(window, (W, H), interpolation=interp).astype(np.float32) / np.float32(255.0)
    got = prepare.network_input(img, H, W, crop)
    assert got.dtype == np.float32 and got.shape == (H, W, 3)
    np.testing.assert_array_equal(got, expected)
    depth = np.random.default_rng(0).uniform(0.5, 5.0, (H, W)).astype(np.float32)
    back = prepare.resize_back(depth, box)
    assert back.dtype == np.float32 and back.shape == (h, w)
    np.testing.assert_array_equal(back, cv2.resize(depth, (w, h), interpolation=cv2.INTER_LINEAR))
    K = np.array([[80.0, 0.5, 49.5], [0.0, 81.0, 34.5], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(prepare.crop_intrinsics(K, x0, y0), K - [[0, 0, x0], [0, 0, y0], [0, 0, 0]])


# ---------------------------------------------------------------------------------------------
# the JAX estimator


@pytest.fixture(scope="module")
def jax_estimator(micro_checkpoint):
    return DepthEstimator.from_checkpoint(micro_checkpoint, height=H, width=W)


def test_size_defaults_to_the_checkpoints_then_infers(micro_checkpoint, tmp_path):
    est = DepthEstimator.from_checkpoint(micro_checkpoint)  # no size recorded: infer's default
    assert (est.height, est.width) == (infer.DEFAULT_HEIGHT, infer.DEFAULT_WIDTH) and not est.crop
    variables, meta = checkpoint.load_variables(micro_checkpoint)
    checkpoint.save_variables(tmp_path / "sized", variables, {**meta, "height": 128, "width": 160})
    est = DepthEstimator.from_checkpoint(tmp_path / "sized", crop=True)
    assert (est.height, est.width, est.crop) == (128, 160, True)
    assert (DepthEstimator.from_checkpoint(tmp_path / "sized", height=H, width=W).height) == H
    with pytest.raises(ValueError, match="height 50"):
        DepthEstimator.from_checkpoint(micro_checkpoint, height=50, width=W)
    with pytest.raises(infer.UserError, match="none"):
        DepthEstimator.from_checkpoint(tmp_path / "none")


@pytest.mark.parametrize("crop", [False, True])
def test_predict_is_the_depth_infer_writes(micro_checkpoint, jax_estimator, tmp_path, crop):
    """`python -m borejax.infer` (batch 1) on a frame and `predict` on the same pixels: the same depth."""
    img = _rgb(90, 150, seed=3)
    cv2.imwrite(str(tmp_path / "frame.png"), img[:, :, ::-1])
    argv = ["--checkpoint", micro_checkpoint, "--input", tmp_path / "frame.png", "--output", tmp_path / "out",
            "--height", H, "--width", W, "--no-progress"] + (["--crop"] if crop else [])
    assert infer.main([str(a) for a in argv]) == 0
    saved = np.load(tmp_path / "out" / "frame_depth.npy")
    est = jax_estimator if not crop else DepthEstimator.from_checkpoint(micro_checkpoint, height=H, width=W, crop=True)
    depth = est.predict(img)
    assert depth.dtype == np.float32 and depth.shape == ((90, 135) if crop else (90, 150))
    np.testing.assert_array_equal(depth, saved)


def test_predict_batch_is_predict_of_each_frame(jax_estimator):
    frames = [_rgb(70, 100, seed=1), _rgb(48, 64, seed=2)]
    batch = jax_estimator.predict_batch(frames)
    assert [d.shape for d in batch] == [(70, 100), (48, 64)]
    for frame, depth in zip(frames, batch):
        np.testing.assert_allclose(depth, jax_estimator.predict(frame), rtol=1e-5)
    # The estimator's own forward, compiled once per batch size (1 and 2 here), not infer's global one.
    assert jax_estimator._forward is not infer.depth_forward() and jax_estimator._forward._cache_size() == 2
    assert jax_estimator.predict_batch([]) == []
    with pytest.raises(ValueError, match="frame 1: expected an RGB uint8"):
        jax_estimator.predict_batch([frames[0], frames[1].astype(np.float32)])


def test_point_cloud_back_projects_the_depth_with_the_windows_K(micro_checkpoint, jax_estimator):
    img = _rgb(90, 150, seed=4)
    K = np.array([[80.0, 0.0, 74.5], [0.0, 82.0, 44.5], [0.0, 0.0, 1.0]])
    depth = jax_estimator.predict(img)
    pts = jax_estimator.point_cloud(depth, K)
    assert pts.shape == (90, 150, 3)
    np.testing.assert_array_equal(pts[..., 2], depth)
    v, u = 10, 30
    np.testing.assert_allclose(pts[v, u], [(u - 74.5) * depth[v, u] / 80, (v - 44.5) * depth[v, u] / 82, depth[v, u]])
    # With crop the depth covers columns 7-141 (a 90x135 window of 2:3): K moves with the window.
    cropped = DepthEstimator.from_checkpoint(micro_checkpoint, height=H, width=W, crop=True)
    depth = cropped.predict(img)
    with pytest.raises(ValueError, match="frame_shape"):
        cropped.point_cloud(depth, K)
    with pytest.raises(ValueError, match="window"):
        cropped.point_cloud(depth[:, 1:], K, frame_shape=img.shape)
    pts = cropped.point_cloud(depth, K, frame_shape=img.shape)
    np.testing.assert_array_equal(pts[..., 2], depth)
    np.testing.assert_allclose(pts[v, u, 0], (u - (74.5 - 7)) * depth[v, u] / 80)
    np.testing.assert_array_equal(cropped.window_intrinsics(K, img.shape), prepare.crop_intrinsics(K, 7, 0))


# ---------------------------------------------------------------------------------------------
# the ONNX estimator


@pytest.fixture(scope="module")
def onnx_files(tmp_path_factory, micro_checkpoint) -> dict[str, pathlib.Path]:
    """The micro checkpoint exported with a dynamic batch, and the same graph with its batch fixed to 2."""
    import onnx

    from borejax.tools import export_onnx

    root = tmp_path_factory.mktemp("predict_onnx")
    dynamic = root / "depthnet_dyn.onnx"
    assert export_onnx.main(["--checkpoint", str(micro_checkpoint), "--height", str(H), "--width", str(W),
                             "--output", str(dynamic), "--dynamic-batch"]) == 0
    model = onnx.load(str(dynamic))
    bx_onnx.set_io_shapes(model, 2, H, W)  # the graph has no shape arithmetic: any fixed batch fits
    static = root / "depthnet_b2.onnx"
    onnx.save(model, str(static))
    return {"dynamic": dynamic, "static": static}


def test_providers_are_tensorrt_then_cuda_then_cpu():
    every = ["CPUExecutionProvider", "CUDAExecutionProvider", "TensorrtExecutionProvider", "AzureExecutionProvider"]
    assert deploy_estimator.choose_providers(None, every) == list(deploy_estimator.PROVIDER_ORDER)
    assert deploy_estimator.choose_providers(None, ["CPUExecutionProvider"]) == ["CPUExecutionProvider"]
    assert deploy_estimator.choose_providers(["cuda", "cpu"], every) == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(ValueError, match="TensorrtExecutionProvider: not in this onnxruntime"):
        deploy_estimator.choose_providers(["tensorrt"], ["CPUExecutionProvider"])


def test_onnx_predict_agrees_with_the_checkpoint(onnx_files, micro_checkpoint, jax_estimator):
    est = DepthEstimator.from_onnx(onnx_files["dynamic"])
    assert isinstance(est, borejax_deploy.DepthEstimator) and isinstance(est, borejax_deploy.Estimator)
    assert (est.height, est.width, est.batch) == (H, W, None)
    available = onnxruntime.get_available_providers()
    assert est.provider == deploy_estimator.choose_providers(None, available)[0] == est.session.get_providers()[0]
    img = _rgb(90, 150, seed=5)
    depth = est.predict(img)
    assert depth.dtype == np.float32 and depth.shape == (90, 150)
    assert bx_onnx.relative_error(depth, jax_estimator.predict(img))["max_rel"] <= RTOL
    cropped = DepthEstimator.from_onnx(onnx_files["dynamic"], providers=["cpu"], crop=True)
    ref = DepthEstimator.from_checkpoint(micro_checkpoint, height=H, width=W, crop=True).predict(img)
    got = cropped.predict(img)
    assert got.shape == ref.shape == (90, 135)
    assert bx_onnx.relative_error(got, ref)["max_rel"] <= RTOL
    with pytest.raises(FileNotFoundError, match="missing.onnx"):
        DepthEstimator.from_onnx(onnx_files["dynamic"].with_name("missing.onnx"))


def test_onnx_predict_batch_is_predict_of_each_frame(onnx_files):
    """A dynamic-batch file runs the frames as one batch; a batch-2 file in chunks of 2 (3 = 2 + 1 padded)."""
    frames = [_rgb(70, 100, seed=1), _rgb(48, 64, seed=2), _rgb(90, 150, seed=3)]
    dynamic = DepthEstimator.from_onnx(onnx_files["dynamic"])
    static = DepthEstimator.from_onnx(onnx_files["static"])
    assert static.batch == 2
    single = [dynamic.predict(f) for f in frames]
    for got in (dynamic.predict_batch(frames), static.predict_batch(frames)):
        assert [d.shape for d in got] == [f.shape[:2] for f in frames]
        for depth, ref in zip(got, single):
            np.testing.assert_allclose(depth, ref, rtol=1e-5)
    np.testing.assert_allclose(static.predict(frames[0]), single[0], rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# the board package: no JAX


def test_the_board_package_imports_without_jax():
    probe = ("import sys, borejax_deploy, borejax_deploy.estimator, borejax_deploy.prepare; "
             "loaded = {'jax', 'flax', 'orbax', 'borejax', 'cv2', 'onnxruntime'} & set(sys.modules); "
             "assert not loaded, loaded")
    proc = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def _python310() -> pathlib.Path:
    """pyenv's Python 3.10 (the board's: JetPack 6, ROS 2 Humble); a machine without it fails the test."""
    try:
        root = subprocess.run(["pyenv", "root"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        root = os.environ.get("PYENV_ROOT", str(pathlib.Path.home() / ".pyenv"))
    found = sorted(pathlib.Path(root).glob("versions/3.10.*/bin/python3.10"))
    if not found:
        pytest.fail(f"no Python 3.10 under {root}/versions (pyenv install 3.10): the board package's test needs it")
    return found[-1]


def _constraints_for_310(path: pathlib.Path) -> pathlib.Path:
    """numpy, onnxruntime and OpenCV pinned at deploy/pyproject.toml's lower bounds. Not the lock:
    its numpy (2.4) and onnxruntime (1.32) have no Python 3.10 builds; the bounds are the newest
    that do, so the test runs the package on the oldest versions it allows."""
    import tomllib

    project = tomllib.loads((REPO / "deploy" / "pyproject.toml").read_text())["project"]
    pins = [d.replace(">=", "==") for d in project["dependencies"] + project["optional-dependencies"]["cpu"]]
    assert all("==" in p and "," not in p for p in pins), pins
    path.write_text("\n".join(pins) + "\n")
    return path


@slow()
def test_board_package_on_python310_without_jax_matches_the_checkpoint(onnx_files, jax_estimator, tmp_path):
    """`pip install ./deploy[cpu]` into a fresh Python 3.10 venv (no JAX there), then
    `borejax_deploy.DepthEstimator(onnx).predict` on a photograph (scikit-image's) agrees with the
    checkpoint's depth computed here in JAX, to the export's parity bound."""
    import skimage.data

    source = tmp_path / "deploy"  # a copy: pip builds in the source tree
    shutil.copytree(REPO / "deploy", source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    venv = tmp_path / "venv310"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "XLA_FLAGS")}

    def run(*cmd, timeout=600):
        proc = subprocess.run([str(c) for c in cmd], cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=timeout)
        assert proc.returncode == 0, f"{cmd}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        return proc.stdout

    run(_python310(), "-m", "venv", venv)
    py = venv / "bin" / "python"
    run(py, "-m", "pip", "install", "-q", "-c", _constraints_for_310(tmp_path / "constraints.txt"),
        f"{source}[cpu]", timeout=900)
    photo = skimage.data.chelsea()  # 300x451 RGB uint8
    np.save(tmp_path / "photo.npy", photo)
    script = ("import sys, importlib.util, numpy as np; from borejax_deploy import DepthEstimator; "
              "assert sys.version_info[:2] == (3, 10), sys.version; "
              "assert importlib.util.find_spec('jax') is None and importlib.util.find_spec('borejax') is None; "
              f"est = DepthEstimator({str(onnx_files['dynamic'])!r}); print(est.provider); "
              f"np.save('depth.npy', est.predict(np.load('photo.npy')))")
    assert run(py, "-c", script).strip().splitlines()[-1] == "CPUExecutionProvider"
    depth = np.load(tmp_path / "depth.npy")
    assert depth.dtype == np.float32 and depth.shape == photo.shape[:2]
    assert bx_onnx.relative_error(depth, jax_estimator.predict(photo))["max_rel"] <= RTOL
