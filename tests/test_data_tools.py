"""borejax/tools/video_to_dataset.py and make_pseudo_depth.py (tools/ runs them) on tiny generated inputs."""

import cv2
import numpy as np
import pytest

from borejax.data import DataError, folders, transforms
from borejax.data import io as dio
from borejax.data.pipeline import TrainLoader
from borejax.tools import make_pseudo_depth as mpd
from borejax.tools import video_to_dataset as v2d


def _texture(h, w, shift, seed=0):
    base = np.random.default_rng(seed).integers(0, 256, (h, w + 64, 3), dtype=np.uint8)
    base = cv2.GaussianBlur(base, (5, 5), 1.0)
    return np.ascontiguousarray(base[:, shift : shift + w])


def _frames():
    """Moving texture with two near-static repeats (frames 3, 4) and a black/white pair whose uint8
    difference would wrap around to ~1 grey level."""
    frames = [_texture(24, 32, 3 * i) for i in range(6)]
    noise = np.random.default_rng(5).integers(-1, 2, frames[2].shape)
    frames[3] = np.clip(frames[2].astype(int) + noise, 0, 255).astype(np.uint8)
    frames[4] = frames[2].copy()
    frames += [np.zeros((24, 32, 3), np.uint8), np.full((24, 32, 3), 255, np.uint8), np.zeros((24, 32, 3), np.uint8)]
    return frames  # kept: 0, 1, 2, 5, black, white, black


def test_video_to_dataset_image_folder(tmp_path):
    src = tmp_path / "frames"
    for i, f in enumerate(_frames()):
        dio.write_image(src / f"f{i:03d}.png", f)
    scene = v2d.convert(src, tmp_path / "out", "walk", hfov=90.0, height=12, width=16, ext=".png", progress=False)
    kept = dio.list_images(scene)
    assert len(kept) == 7
    # Near-static frames dropped, the rest in order (compare the resized originals).
    expect = [0, 1, 2, 5, 6, 7, 8]
    for path, i in zip(kept, expect):
        np.testing.assert_array_equal(dio.read_image(path), transforms.resize(_frames()[i], 12, 16))
    K = dio.read_intrinsics(scene / "cam.txt")
    f = 16.0 / 2.0  # hfov 90 at the input width 32 -> f = 16, then halved by the resize
    np.testing.assert_allclose(K, [[f, 0, (15.5 + 0.5) * 0.5 - 0.5], [0, f, (11.5 + 0.5) * 0.5 - 0.5], [0, 0, 1]])
    assert (tmp_path / "out" / "training" / "train.txt").read_text() == "walk\n"
    with pytest.raises(DataError, match="already exists"):
        v2d.convert(src, tmp_path / "out", "walk", hfov=90.0, progress=False)
    # The scene works as training data right away (no pseudo depth yet).
    loader = TrainLoader(tmp_path / "out", height=8, width=8, batch_size=2, seed=0, pseudo_dir=None, num_workers=0)
    assert loader.num_samples == 5 and loader.batch(0)["ref_imgs"].shape == (2, 2, 8, 8, 3)


def test_video_to_dataset_crop_keeps_pixels_square(tmp_path):
    """--crop: the centred window of the output's aspect ratio, then the resize; K follows both."""
    src = tmp_path / "frames"
    for i, f in enumerate(_frames()):
        dio.write_image(src / f"f{i:03d}.png", f)
    scene = v2d.convert(src, tmp_path / "out", "sq", hfov=90.0, height=12, width=12, crop=True, ext=".png",
                        progress=False)
    for path, i in zip(dio.list_images(scene), [0, 1, 2, 5, 6, 7, 8]):
        np.testing.assert_array_equal(dio.read_image(path), transforms.resize(_frames()[i][:, 4:28], 12, 12))
    # f = 16 at 32 wide; the 24x24 window starts at x 4 (cx 15.5 -> 11.5); then halved
    K = dio.read_intrinsics(scene / "cam.txt")
    np.testing.assert_allclose(K, [[8.0, 0, 5.5], [0, 8.0, 5.5], [0, 0, 1]])
    stretched = v2d.convert(src, tmp_path / "out", "st", hfov=90.0, height=12, width=12, ext=".png", progress=False)
    K = dio.read_intrinsics(stretched / "cam.txt")
    assert K[0, 0] == pytest.approx(6.0) and K[1, 1] == pytest.approx(8.0)  # without --crop: stretched
    assert transforms.centre_crop_box(24, 32, 256, 320) == (0, 1, 24, 30)
    assert transforms.centre_crop_box(1080, 1920, 256, 320) == (0, 285, 1080, 1350)
    assert transforms.centre_crop_box(480, 640, 256, 832) == (141, 0, 197, 640)
    with pytest.raises(DataError, match="--crop needs --height"):
        v2d.convert(src, tmp_path / "out", "x", hfov=90.0, crop=True, progress=False)


def test_video_to_dataset_video_file_and_K_file(tmp_path):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    assert writer.isOpened()
    for f in _frames():
        writer.write(f[:, :, ::-1])
    writer.release()
    kfile = tmp_path / "K.txt"
    kfile.write_text("30 0 15.5\n0 30 11.5\n0 0 1\n")
    assert v2d.main(["--input", str(video), "--output", str(tmp_path / "out"), "--K", str(kfile), "--list", "val"]) == 0
    scene = tmp_path / "out" / "training" / "clip"
    assert len(dio.list_images(scene)) == 7  # lossy video: same decisions with the 2-grey-level threshold
    np.testing.assert_allclose(dio.read_intrinsics(scene / "cam.txt"), np.loadtxt(kfile))
    assert (tmp_path / "out" / "training" / "val.txt").read_text() == "clip\n"
    with pytest.raises(SystemExit):  # both --K and --hfov: argparse refuses
        v2d.main(["--input", str(video), "--output", str(tmp_path / "o2"), "--K", str(kfile), "--hfov", "60"])
    with pytest.raises(SystemExit):  # everything static: too few frames kept
        v2d.main(["--input", str(video), "--output", str(tmp_path / "o3"), "--hfov", "60", "--min-diff", "1000"])
    assert not (tmp_path / "o3" / "training" / "clip").exists()  # nothing half-written


def _tiny_onnx(path, h, w, dynamic=False):
    """image (1,3,h,w) -> mean over channels + 0.5 -> (1,1,h,w)."""
    import onnx
    from onnx import TensorProto, helper

    shape = [1, 3, "H", "W"] if dynamic else [1, 3, h, w]
    out_shape = [1, 1, "H", "W"] if dynamic else [1, 1, h, w]
    graph = helper.make_graph(
        [helper.make_node("ReduceMean", ["image"], ["m"], axes=[1], keepdims=1),
         helper.make_node("Add", ["m", "half"], ["depth"])],
        "tiny_teacher",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, out_shape)],
        [helper.make_tensor("half", TensorProto.FLOAT, [], [0.5])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)


@pytest.fixture()
def dataset(tmp_path):
    src = tmp_path / "frames"
    for i, f in enumerate(_frames()[:6]):
        dio.write_image(src / f"f{i:03d}.png", f)
    v2d.convert(src, tmp_path / "ds", "s0", hfov=60.0, ext=".png", progress=False)
    return tmp_path / "ds"


@pytest.mark.parametrize("kind", ["depth", "disparity"])
def test_make_pseudo_depth(tmp_path, dataset, kind):
    model = tmp_path / "teacher.onnx"
    _tiny_onnx(model, 8, 10)
    assert mpd.main(["--model", str(model), "--root", str(dataset), "--output-kind", kind,
                     "--mean", "0,0,0", "--std", "1,1,1"]) == 0  # input size read from the model
    scene = folders.load_scene(dataset / "training" / "s0")  # counts and names match the frames
    for i, frame in enumerate(scene.frames):
        rgb = dio.read_image(frame)
        small = transforms.resize(rgb, 8, 10).astype(np.float32) / 255.0
        out = transforms.resize(small.mean(axis=2) + 0.5, *rgb.shape[:2])
        want = out if kind == "depth" else 1.0 / np.maximum(out, 0.01 * out.max())
        got = folders.read_pseudo_depth(scene, i)
        np.testing.assert_allclose(got, want, atol=want.max() / 65535 * 0.51 + 1e-6)
    loader = TrainLoader(dataset, height=8, width=8, batch_size=2, seed=0, num_workers=0)
    assert loader.batch(0)["pseudo_depth"].min() > 0
    with pytest.raises(SystemExit):  # exists: needs --overwrite
        mpd.main(["--model", str(model), "--root", str(dataset), "--output-kind", kind])


def test_make_pseudo_depth_dynamic_input_needs_size(tmp_path, dataset):
    model = tmp_path / "dyn.onnx"
    _tiny_onnx(model, 8, 10, dynamic=True)
    with pytest.raises(DataError, match="pass --input-size"):
        mpd.Teacher(model, output_kind="depth")
    teacher = mpd.Teacher(model, input_size=(6, 8), output_kind="depth", mean=(0, 0, 0), std=(1, 1, 1))
    assert teacher.depth(np.zeros((12, 16, 3), np.uint8)).shape == (12, 16)
    with pytest.raises(DataError, match="ONNX model not found"):
        mpd.Teacher(tmp_path / "nope.onnx")
    counts, scale = mpd.encode_depth(np.array([[0.0, 1.0], [2.0, 4.0]], np.float32))
    assert counts[0, 0] == 0 and counts.max() == 65535 and counts[0, 1] * scale == pytest.approx(1.0, rel=1e-4)


def test_help_texts(capsys):
    for mod in (v2d, mpd):
        with pytest.raises(SystemExit) as e:
            mod.main(["--help"])
        assert e.value.code == 0
        text = capsys.readouterr().out
        assert "writes" in text.lower() and "example" in text.lower()
