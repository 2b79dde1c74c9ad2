"""borejax.data.folders / testsets: SC-Depth layout, bad input, NYUv2 / KITTI / iBims-1 loaders on
tiny files the tests write themselves."""

import os
import pathlib

import cv2
import numpy as np
import pytest

from borejax.data import DataError, folders, testsets
from borejax.data import io as dio
from borejax.data.pipeline import eval_batches

K_TEXT = "10 0 7.5\n0 11 5.5\n0 0 1\n"


def make_scene(root: pathlib.Path, name: str, n: int = 5, h: int = 12, w: int = 16, *, pseudo: bool = True,
               depth: bool = True, labels: bool = False, ext: str = ".png", split: str | None = "train", seed: int = 0):
    folder = root / "training" / name
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        dio.write_image(folder / f"{i:04d}{ext}", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        if pseudo:
            dio.write_png(folder / "pseudo_depth" / f"{i:04d}.png", rng.integers(1, 60000, (h, w)).astype(np.uint16))
        if depth:
            dio.write_png(folder / "depth" / f"{i:04d}.png", rng.integers(0, 50000, (h, w)).astype(np.uint16))
        if labels:
            dio.write_png(folder / "label" / f"{i:04d}.png", rng.integers(0, 7, (h, w)).astype(np.uint8))
    (folder / "cam.txt").write_text(K_TEXT)
    if split:
        with open(root / "training" / f"{split}.txt", "a") as f:
            f.write(name + "\n")
    return folder


def test_scene_and_samples(tmp_path):
    make_scene(tmp_path, "a", n=5)
    make_scene(tmp_path, "b", n=7, ext=".jpg")
    scenes = folders.training_scenes(tmp_path, frame_k=1, num_refs=2)
    assert [s.name for s in scenes] == ["a", "b"]
    np.testing.assert_array_equal(scenes[0].K, [[10, 0, 7.5], [0, 11, 5.5], [0, 0, 1]])
    assert [p.name for p in scenes[1].frames][:2] == ["0000.jpg", "0001.jpg"]
    assert [p.name for p in scenes[1].pseudo][:2] == ["0000.png", "0001.png"]
    samples = folders.frame_samples(scenes, 1, 2)
    assert len(samples) == 3 + 5
    np.testing.assert_array_equal(samples[0], [0, 1, 0, 2])
    np.testing.assert_array_equal(samples[-1], [1, 5, 4, 6])
    assert len(folders.frame_samples(scenes, 2, 4)) == 0  # refs t-4..t+4 need 9 frames: none has them
    s3 = folders.frame_samples(scenes, 2, 2)
    np.testing.assert_array_equal(s3[0], [0, 2, 0, 4])
    assert folders.reference_offsets(1, 1) == (-1,)
    assert folders.reference_offsets(1, 4) == (-2, -1, 1, 2)
    with pytest.raises(DataError, match="num_refs"):
        folders.reference_offsets(1, 3)


def test_frame_index_and_pseudo_scale(tmp_path):
    folder = make_scene(tmp_path, "a", n=6)
    (folder / "frame_index.txt").write_text("0\n2\n4\n5\n")
    (folder / "pseudo_depth" / "scale.txt").write_text("".join(f"{i:04d}.png {0.5 * (i + 1)}\n" for i in range(6)))
    scene = folders.load_scene(folder)
    assert [p.name for p in scene.frames] == ["0000.png", "0002.png", "0004.png", "0005.png"]
    assert [p.name for p in scene.pseudo] == ["0000.png", "0002.png", "0004.png", "0005.png"]
    raw = cv2.imread(str(folder / "pseudo_depth" / "0002.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    np.testing.assert_allclose(folders.read_pseudo_depth(scene, 1), raw * 1.5)
    (folder / "pseudo_depth" / "scale.txt").unlink()
    scene = folders.load_scene(folder)
    np.testing.assert_allclose(folders.read_pseudo_depth(scene, 1), raw * folders.PSEUDO_PNG_UNIT)


@pytest.mark.parametrize("case,match", [
    ("missing_cam", r"cam\.txt: camera intrinsics file not found"),
    ("k_shape", r"cam\.txt: expected a 3x3 K \(9 numbers\), got 12"),
    ("k_text", r"cam\.txt: expected a 3x3 K of numbers"),
    ("short", r"a: 2 frames, but a sample needs at least 3"),
    ("pseudo_count", r"pseudo_depth: 4 pseudo-depth files for 5 frames"),
    ("pseudo_names", r"pseudo_depth: no pseudo-depth file for frame"),
    ("empty", r"a: no images found"),
    ("no_list", r"train\.txt: scene list not found"),
    ("missing_scene", r"ghost: scene folder not found"),
    ("frame_index", r"frame_index\.txt: indices \[9\] outside"),
])
def test_bad_layout_errors(tmp_path, case, match):
    folder = make_scene(tmp_path, "a", n=2 if case == "short" else 5)
    if case == "missing_cam":
        (folder / "cam.txt").unlink()
    elif case == "k_shape":
        (folder / "cam.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    elif case == "k_text":
        (folder / "cam.txt").write_text("fx fy\n")
    elif case == "pseudo_count":
        (folder / "pseudo_depth" / "0003.png").unlink()
    elif case == "pseudo_names":
        (folder / "pseudo_depth" / "0003.png").rename(folder / "pseudo_depth" / "x.png")
    elif case == "empty":
        for p in folder.glob("*.png"):
            p.unlink()
    elif case == "no_list":
        (tmp_path / "training" / "train.txt").unlink()
    elif case == "missing_scene":
        (tmp_path / "training" / "train.txt").write_text("a\nghost\n")
    elif case == "frame_index":
        (folder / "frame_index.txt").write_text("0\n9\n")
    with pytest.raises(DataError, match=match):
        folders.training_scenes(tmp_path)


def test_unreadable_image_names_file(tmp_path):
    folder = make_scene(tmp_path, "a")
    (folder / "0002.png").write_bytes(b"not a png at all")
    with pytest.raises(DataError, match=r"0002\.png: cannot decode image"):
        dio.read_image(folder / "0002.png")
    with pytest.raises(DataError, match=r"depth/0001x\.png: file not found"):
        dio.read_depth(folder / "depth" / "0001x.png", 5000)
    with pytest.raises(DataError, match=r"cannot decode"):
        from borejax.data.pipeline import TrainLoader

        TrainLoader(tmp_path, height=8, width=8, batch_size=3, seed=0, num_workers=0, augment=False).batch(0)


def test_validation_depth_scales(tmp_path):
    folder = make_scene(tmp_path, "v", n=3, split="val")
    items = folders.validation_items(tmp_path)
    assert [i.name for i in items] == ["v/0000", "v/0001", "v/0002"]
    raw = cv2.imread(str(folder / "depth" / "0001.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(items[1].load()["depth"], raw / 5000.0, rtol=1e-6)  # NYU convention
    kitti = folders.validation_items(tmp_path, depth_scale=folders.KITTI_PNG_SCALE)
    d = kitti[1].load()["depth"]
    np.testing.assert_allclose(d, raw / 256.0, rtol=1e-6)
    assert np.all(d[raw == 0] == 0)  # sparse: 0 stays invalid
    # npy GT is metres.
    for p in (folder / "depth").glob("*.png"):
        np.save(p.with_suffix(".npy"), np.full((12, 16), 2.5, np.float32))
        p.unlink()
    assert np.all(folders.validation_items(tmp_path)[0].load()["depth"] == 2.5)


def test_test_layout_and_mismatch(tmp_path):
    color, depth = tmp_path / "testing" / "color", tmp_path / "testing" / "depth"
    rng = np.random.default_rng(1)
    sizes = [(12, 16), (12, 16), (10, 14)]
    for i, (h, w) in enumerate(sizes):
        dio.write_image(color / f"img{i}.jpg", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        dio.write_png(depth / f"img{i}.png", np.full((h, w), 5000 * (i + 1), np.uint16))
    batches = list(eval_batches(tmp_path, "test", height=8, width=8, batch_size=4))
    # The GT size changes at img2, so the batch is cut there.
    assert [b["name"] for b in batches] == [["img0", "img1"], ["img2"]]
    assert batches[0]["img"].shape == (2, 8, 8, 3) and batches[0]["img"].dtype == np.float32
    assert batches[0]["depth"].shape == (2, 12, 16) and batches[1]["depth"].shape == (1, 10, 14)
    np.testing.assert_allclose(batches[0]["depth"][1], 2.0)
    (depth / "img1.png").rename(depth / "other.png")
    with pytest.raises(DataError, match="no GT depth file for frame"):
        folders.test_items(tmp_path)


# ----------------------------------------------------------------------------------------------
# NYUv2 labelled .mat


def test_nyu_labeled_mat(tmp_path):
    h5py = pytest.importorskip("h5py")
    import scipy.io

    rng = np.random.default_rng(2)
    n, H, W = 4, 6, 8
    images = rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    depths = rng.uniform(0.5, 9.0, (n, H, W)).astype(np.float32)
    mat = tmp_path / "nyu_depth_v2_labeled.mat"
    with h5py.File(mat, "w") as f:  # MATLAB v7.3 stores arrays transposed: (N, 3, W, H), (N, W, H)
        f["images"] = images.transpose(0, 3, 2, 1)
        f["depths"] = depths.transpose(0, 2, 1)
    splits = tmp_path / "splits.mat"
    scipy.io.savemat(splits, {"testNdxs": np.array([[2], [4]], np.float64), "trainNdxs": np.array([[1], [3]])})
    items = testsets.nyu_labeled(mat, splits)
    assert [it.name for it in items] == ["nyu_0002", "nyu_0004"]
    sample = items[1].load()
    np.testing.assert_array_equal(sample["img"], images[3])
    np.testing.assert_allclose(sample["depth"], depths[3])
    txt = tmp_path / "test_idx.txt"
    txt.write_text("1\n3\n")
    assert [it.index for it in testsets.nyu_labeled(mat, txt)] == [0, 2]
    batches = list(eval_batches(mat, "nyu_labeled", height=4, width=4, batch_size=8, split_file=splits))
    assert batches[0]["depth"].shape == (2, H, W) and batches[0]["img"].shape == (2, 4, 4, 3)
    txt.write_text("0\n")
    with pytest.raises(DataError, match="1-based"):
        testsets.nyu_labeled(mat, txt)
    txt.write_text("9\n")
    with pytest.raises(DataError, match="beyond the 4 images"):
        testsets.nyu_labeled(mat, txt)


# ----------------------------------------------------------------------------------------------
# KITTI Eigen split


def _kitti_tree(root: pathlib.Path):
    date, drive = "2011_09_26", "2011_09_26_drive_0002_sync"
    base = root / date / drive
    img = np.zeros((10, 20, 3), np.uint8)
    for cam in (2, 3):
        dio.write_image(base / f"image_0{cam}" / "data" / "0000000069.png", img)
    # Identity calibration except the camera: fx = fy = 10, cx = 10, cy = 5; velodyne x forward
    # maps to camera z through the rotation in calib_velo_to_cam (x_cam = -y_velo, y_cam = -z_velo).
    (root / date / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\nR_rect_00: 1 0 0 0 1 0 0 0 1\n"
        "P_rect_02: 10 0 10 0 0 10 5 0 0 0 1 0\nP_rect_03: 10 0 10 0 0 10 5 0 0 0 1 0\n")
    (root / date / "calib_velo_to_cam.txt").write_text("calib_time: x\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n")
    pts = np.array([
        [4.0, 0.0, 0.0, 1.0],    # straight ahead: pixel (10, 5) -> stored at (9, 4)
        [2.0, 0.0, 0.0, 1.0],    # same pixel, nearer: kept
        [4.0, -2.0, -1.0, 1.0],  # u = 10 + 10*2/4 = 15, v = 5 + 10*1/4 = 7.5 -> round 8 -> (14, 7)
        [-3.0, 0.0, 0.0, 1.0],   # behind the sensor: dropped
    ], np.float32)
    (base / "velodyne_points" / "data").mkdir(parents=True)
    pts.tofile(base / "velodyne_points" / "data" / "0000000069.bin")
    gt = np.zeros((10, 20), np.uint16)
    gt[3, 4] = 256 * 7
    dio.write_png(root / "annotated" / "val" / drive / "proj_depth" / "groundtruth" / "image_02" / "0000000069.png", gt)
    return f"{date}/{drive}"


def test_kitti_eigen(tmp_path):
    drive = _kitti_tree(tmp_path)
    split = tmp_path / "eigen.txt"
    split.write_text(f"{drive} 69 l\n{drive}/image_03/data/0000000069.png\n")
    items = testsets.kitti_eigen(tmp_path, split)
    assert [it.cam for it in items] == [2, 3]
    depth = items[0].load()["depth"]
    assert depth.shape == (10, 20)
    assert depth[4, 9] == pytest.approx(2.0) and depth[7, 14] == pytest.approx(4.0)
    assert np.count_nonzero(depth) == 2
    one = tmp_path / "eigen_benchmark.txt"
    one.write_text(f"{drive} 69 l\n")
    d = testsets.kitti_eigen(tmp_path, one, gt_root=tmp_path / "annotated")[0].load()["depth"]
    assert d[3, 4] == pytest.approx(7.0) and np.count_nonzero(d) == 1
    bad = tmp_path / "bad.txt"
    bad.write_text("just-one-token-without-frame\n")
    with pytest.raises(DataError, match=r"bad\.txt:1: cannot parse"):
        testsets.kitti_eigen(tmp_path, bad)
    missing = tmp_path / "missing.txt"
    missing.write_text(f"{drive} 70 l\n")
    with pytest.raises(DataError, match="0000000070.png: image for"):
        testsets.kitti_eigen(tmp_path, missing)


# ----------------------------------------------------------------------------------------------
# iBims-1


def test_ibims(tmp_path):
    import scipy.io

    rng = np.random.default_rng(3)
    H, W = 6, 8
    depth = rng.uniform(1.0, 5.0, (H, W))
    edges = np.zeros((H, W), np.uint8)
    edges[2, :] = 1
    mask_invalid = np.ones((H, W), np.uint8)
    mask_invalid[0, 0] = 0
    mask_transp = np.ones((H, W), np.uint8)
    mask_transp[1, 1] = 0
    data = {"rgb": rng.integers(0, 256, (H, W, 3), dtype=np.uint8), "depth": depth, "edges": edges,
            "calib": np.array([[5.0, 0, 4], [0, 5.0, 3], [0, 0, 1]]), "mask_invalid": mask_invalid,
            "mask_transp": mask_transp}
    scipy.io.savemat(tmp_path / "corridor_01.mat", {"data": data})
    (tmp_path / "imagelist.txt").write_text("corridor_01\n")
    item = testsets.ibims(tmp_path)[0]
    out = item.load()
    np.testing.assert_array_equal(out["img"], data["rgb"])
    assert out["edges"].dtype == bool and out["edges"][2].all() and out["edges"].sum() == W
    assert out["depth"][0, 0] == 0 and out["depth"][1, 1] == 0  # masked
    np.testing.assert_allclose(out["depth"][3], depth[3].astype(np.float32))
    np.testing.assert_allclose(out["K"][0, 0], 5.0)
    batch = next(eval_batches(tmp_path, "ibims", height=4, width=4, batch_size=2))
    assert batch["edges"].shape == (1, H, W) and batch["name"] == ["corridor_01"]
    (tmp_path / "imagelist.txt").write_text("corridor_01\nmissing_02\n")
    with pytest.raises(DataError, match=r"missing_02\.mat: listed in"):
        testsets.ibims(tmp_path)


def test_eval_split_errors(tmp_path):
    with pytest.raises(DataError, match="unknown evaluation split"):
        list(eval_batches(tmp_path, "bogus", height=4, width=4, batch_size=1))
    with pytest.raises(DataError, match="needs split_file"):
        list(eval_batches(tmp_path, "kitti_eigen", height=4, width=4, batch_size=1))


def test_files_written_through_a_temporary_name_get_the_umask_mode(tmp_path):
    """mkstemp / mkdtemp make 0600 / 0700; what borejax writes and renames must be as readable as a
    plainly written file (an ONNX file copied to a board, a dataset shared by a container)."""
    from borejax.data import io as dio
    from borejax.export.onnx import save_atomic
    from onnx import TensorProto, helper

    old = os.umask(0o022)
    try:
        dio.write_text(tmp_path / "a.txt", "x\n")
        with dio.atomic_directory(tmp_path / "d") as d:
            (d / "f").write_text("y")
        g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
        save_atomic(helper.make_model(g), tmp_path / "m.onnx")
        os.umask(0o077)
        dio.write_text(tmp_path / "private.txt", "z\n")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755
    assert (tmp_path / "m.onnx").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "private.txt").stat().st_mode & 0o777 == 0o600  # the umask is honoured, not replaced
