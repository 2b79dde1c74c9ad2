"""borejax.infer: image / folder / video → npy, 16-bit png, colour png, ply; bad input fails cleanly.

One random-weight DepthNet checkpoint and one compiled forward (64x96, batch 2) for the module;
`borejax.infer.depth_forward` is shared, so test_evaluate reuses the compilation in the same run.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from borejax import checkpoint, infer, viz
from borejax.models import DepthNet
from tests.marks import slow

H, W = 64, 96  # network size used by the tests (multiples of 32)
BATCH = 2
# These tests check the plumbing around the network (checkpoints, resizing, batching, outputs),
# so they use the reduced encoder, which traces and compiles in seconds; the published encoders'
# outputs are checked against the official code in tests/test_models.py and tests/test_export.py.
ENCODER = "mpvit_micro"


def random_depthnet_variables(seed: int = 0, encoder: str = ENCODER) -> dict:
    """DepthNet variables with random values, without compiling `init` (shapes from eval_shape).

    BatchNorm statistics are randomised too, so that normalisation is not the identity."""
    shapes = jax.eval_shape(DepthNet(encoder=encoder).init, jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3)))
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if "var" in name or "scale" in name:
            return rng.uniform(0.5, 1.5, leaf.shape).astype(np.float32)
        if "bias" in name or "mean" in name:
            return (0.1 * rng.standard_normal(leaf.shape)).astype(np.float32)
        fan_in = int(np.prod(leaf.shape[:-1])) or 1
        return (rng.standard_normal(leaf.shape) / np.sqrt(fan_in)).astype(np.float32)

    return jax.tree_util.tree_map_with_path(fill, shapes)


def make_checkpoint(directory: pathlib.Path, seed: int = 0) -> pathlib.Path:
    checkpoint.save_variables(directory, random_depthnet_variables(seed), {"model": "depthnet", "encoder": ENCODER})
    return directory


def _rgb(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([x / w, y / h, (x + y) / (h + w)], -1) * 200
    return np.clip(base + rng.uniform(0, 55, (h, w, 3)), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def setup(tmp_path_factory, micro_checkpoint):
    root = tmp_path_factory.mktemp("infer")
    ckpt = micro_checkpoint
    imgs = root / "imgs"
    imgs.mkdir()
    # Three images of different sizes (none at network size): exercises resize there and back,
    # and a short last batch (3 = 2 + 1, padded).
    sizes = [(70, 100), (48, 64), (90, 120)]
    for k, (h, w) in enumerate(sizes):
        cv2.imwrite(str(imgs / f"im{k}.png"), _rgb(h, w, k)[:, :, ::-1])
    return {"root": root, "ckpt": ckpt, "imgs": imgs, "sizes": sizes}


def _run(*argv) -> int:
    return infer.main([str(a) for a in argv] + ["--no-progress"])


@pytest.fixture(scope="module")
def folder_run(setup):
    out = setup["root"] / "out_folder"
    K = setup["root"] / "cam.txt"
    K.write_text("80 0 49.5\n0 80 34.5\n0 0 1\n")
    rc = _run("--checkpoint", setup["ckpt"], "--input", setup["imgs"], "--output", out,
              "--height", H, "--width", W, "--batch-size", BATCH, "--ply", "--intrinsics", K)
    assert rc == 0
    return out


def test_folder_writes_every_output_at_input_size(setup, folder_run):
    for k, (h, w) in enumerate(setup["sizes"]):
        depth = np.load(folder_run / f"im{k}_depth.npy")
        assert depth.shape == (h, w) and depth.dtype == np.float32
        assert np.isfinite(depth).all() and (depth > 0).all()
        png16 = cv2.imread(str(folder_run / f"im{k}_depth.png"), cv2.IMREAD_UNCHANGED)
        assert png16.dtype == np.uint16 and png16.shape == (h, w)
        # Documented scale: millimetres.
        np.testing.assert_array_equal(png16, np.clip(np.round(depth.astype(np.float64) * 1000), 0, 65535))
        assert (folder_run / f"im{k}.ply").is_file()
    assert not list(folder_run.glob(".*")), "staging files left behind"


def test_depth_matches_direct_forward(setup, folder_run):
    """The saved depth is the network's at network size, resized back bilinearly."""
    from borejax.data import transforms

    variables, _ = checkpoint.load_variables(setup["ckpt"])
    img = cv2.imread(str(setup["imgs"] / "im0.png"))[:, :, ::-1]
    net_in = transforms.resize(img, H, W).astype(np.float32)[None] / 255.0
    net_in = np.concatenate([net_in, np.zeros_like(net_in)])
    depth = np.asarray(infer.depth_forward()(DepthNet(encoder=ENCODER), variables, net_in))[0, ..., 0]
    h, w = setup["sizes"][0]
    expected = cv2.resize(depth, (w, h), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(np.load(folder_run / "im0_depth.npy"), expected, rtol=1e-5)


def test_color_png_is_rgb_colormap(folder_run):
    depth = np.load(folder_run / "im1_depth.npy")
    bgr = cv2.imread(str(folder_run / "im1_color.png"), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(bgr[:, :, ::-1], viz.colorize(depth, invert=True))
    # magma's top is light yellow (red > blue): in the file's own channel order (cv2: BGR) the
    # nearest pixel must read blue < red, i.e. the png holds RGB, not a swapped copy.
    lut = viz.colorize(np.linspace(1, 2, 256).reshape(1, -1))
    assert lut[0, -1, 0] > lut[0, -1, 2]
    near = np.unravel_index(np.argmin(depth), depth.shape)
    assert bgr[near][2] > bgr[near][0]


def test_ply_backprojects_with_intrinsics(setup, folder_run):
    h, w = setup["sizes"][0]
    data = (folder_run / "im0.ply").read_bytes()
    head, body = data.split(b"end_header\n", 1)
    assert b"format binary_little_endian 1.0" in head and f"element vertex {h * w}".encode() in head
    rec = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    depth = np.load(folder_run / "im0_depth.npy")
    img = cv2.imread(str(setup["imgs"] / "im0.png"))[:, :, ::-1]
    v, u = 10, 30
    p = rec[v * w + u]
    z = depth[v, u]
    np.testing.assert_allclose([p["x"], p["y"], p["z"]], [(u - 49.5) * z / 80, (v - 34.5) * z / 80, z], rtol=1e-5)
    assert (p["r"], p["g"], p["b"]) == tuple(img[v, u])


def test_single_image_and_fov(setup, tmp_path):
    out = tmp_path / "single"
    assert _run("--checkpoint", setup["ckpt"], "--input", setup["imgs"] / "im1.png", "--output", out,
                "--height", H, "--width", W, "--batch-size", BATCH, "--ply", "--fov", 90) == 0
    assert sorted(p.name for p in out.iterdir()) == ["im1.ply", "im1_color.png", "im1_depth.npy", "im1_depth.png"]
    K = infer.intrinsics_from_fov(90.0, 48, 64)
    assert K[0, 0] == pytest.approx(32.0) and K[0, 2] == pytest.approx(31.5)


def test_crop_is_the_centre_window_with_its_K(setup, tmp_path):
    """--crop on a 90x120 image for a 64x96 network: the same outputs as the plain run on the
    image's centred 80x120 window (rows 5-84) with the window's K, for depth, colour and --ply."""
    full = cv2.imread(str(setup["imgs"] / "im2.png"))
    win = tmp_path / "win"
    win.mkdir()
    cv2.imwrite(str(win / "im2.png"), full[5:85])
    (tmp_path / "K.txt").write_text("80 0 59.5\n0 80 44.5\n0 0 1\n")
    (tmp_path / "Kwin.txt").write_text("80 0 59.5\n0 80 39.5\n0 0 1\n")
    common = ["--height", H, "--width", W, "--batch-size", BATCH, "--ply"]
    assert _run("--checkpoint", setup["ckpt"], "--input", setup["imgs"] / "im2.png", "--output", tmp_path / "c",
                "--crop", "--intrinsics", tmp_path / "K.txt", *common) == 0
    assert _run("--checkpoint", setup["ckpt"], "--input", win / "im2.png", "--output", tmp_path / "w",
                "--intrinsics", tmp_path / "Kwin.txt", *common) == 0
    cropped = np.load(tmp_path / "c" / "im2_depth.npy")
    assert cropped.shape == (80, 120)
    np.testing.assert_array_equal(cropped, np.load(tmp_path / "w" / "im2_depth.npy"))
    for name in ("im2_depth.png", "im2_color.png", "im2.ply"):
        assert (tmp_path / "c" / name).read_bytes() == (tmp_path / "w" / name).read_bytes(), name
    # --fov is the input's field of view: the window keeps its focal length.
    assert _run("--checkpoint", setup["ckpt"], "--input", setup["imgs"] / "im2.png", "--output", tmp_path / "f",
                "--crop", "--fov", 90, *common) == 0
    K = infer.intrinsics_from_fov(90.0, 90, 120)
    (tmp_path / "Kfov.txt").write_text(f"{K[0, 0]} 0 {K[0, 2]}\n0 {K[1, 1]} {K[1, 2] - 5}\n0 0 1\n")
    assert _run("--checkpoint", setup["ckpt"], "--input", win / "im2.png", "--output", tmp_path / "wf",
                "--intrinsics", tmp_path / "Kfov.txt", *common) == 0
    assert (tmp_path / "f" / "im2.ply").read_bytes() == (tmp_path / "wf" / "im2.ply").read_bytes()


def test_video_frames(setup, tmp_path):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (80, 60))
    assert writer.isOpened()
    for k in range(3):
        writer.write(_rgb(60, 80, 10 + k)[:, :, ::-1])
    writer.release()
    base = ("--checkpoint", setup["ckpt"], "--input", video, "--height", H, "--width", W, "--batch-size", BATCH)

    def frames_of(path):
        cap = cv2.VideoCapture(str(path))
        got = []
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            got.append(bgr)
        cap.release()
        return got

    # By default one playable video and nothing per frame.
    out = tmp_path / "vid"
    assert _run(*base, "--output", out) == 0
    assert sorted(p.name for p in out.iterdir()) == ["clip_depth.mp4"]
    got = frames_of(out / "clip_depth.mp4")
    assert len(got) == 3 and got[0].shape == (60, 80, 3)
    assert got[0].std() > 1  # a colour map, not a blank frame

    # --side-by-side: the input on the left; --npy: one (frames, H, W) stack; --frames: per-frame files too.
    out = tmp_path / "vid2"
    assert _run(*base, "--output", out, "--side-by-side", "--npy", "--frames") == 0
    got = frames_of(out / "clip_depth.mp4")
    assert len(got) == 3 and got[0].shape == (60, 160, 3)
    first_input = _rgb(60, 80, 10)[:, :, ::-1].astype(np.float32)
    assert np.abs(got[0][:, :80].astype(np.float32) - first_input).mean() < 25  # MJPG then mp4v: lossy twice
    stack = np.load(out / "clip_depth.npy")
    assert stack.shape == (3, 60, 80) and stack.dtype == np.float32
    for k in range(3):
        np.testing.assert_array_equal(np.load(out / f"clip_{k:06d}_depth.npy"), stack[k])
    assert not list(out.glob("*.raw")) and not list(out.glob(".infer-*"))


def _fails(capsys, *argv) -> str:
    assert _run(*argv) != 0
    return capsys.readouterr().err


def test_bad_inputs_name_the_problem_and_write_nothing(setup, tmp_path, capsys):
    ck, imgs = setup["ckpt"], setup["imgs"]
    size = ("--height", H, "--width", W, "--batch-size", BATCH)
    out = tmp_path / "never"
    err = _fails(capsys, "--checkpoint", tmp_path / "nope", "--input", imgs, "--output", out, *size)
    assert "nope" in err and "--checkpoint" in err
    # A checkpoint of another model.
    other = tmp_path / "pose"
    checkpoint.save_variables(other, {"params": {"w": np.zeros(3, np.float32)}}, {"model": "posenet"})
    assert "posenet" in _fails(capsys, "--checkpoint", other, "--input", imgs, "--output", out, *size)
    # A DepthNet checkpoint whose variables do not fit.
    bad = tmp_path / "bad"
    v = random_depthnet_variables()
    v["params"]["decoder"].pop(sorted(v["params"]["decoder"])[0])
    checkpoint.save_variables(bad, v, {"model": "depthnet", "encoder": ENCODER})
    assert "do not fit" in _fails(capsys, "--checkpoint", bad, "--input", imgs, "--output", out, *size)
    # An unreadable image inside a folder: named, and no partial output.
    broken = tmp_path / "broken"
    broken.mkdir()
    cv2.imwrite(str(broken / "a.png"), _rgb(40, 40, 0))
    (broken / "b.png").write_bytes(b"not a png")
    err = _fails(capsys, "--checkpoint", ck, "--input", broken, "--output", out, *size)
    assert "b.png" in err
    assert not out.exists()
    # Sizes the network cannot take.
    assert "--height 50" in _fails(capsys, "--checkpoint", ck, "--input", imgs, "--output", out,
                                   "--height", 50, "--width", W)
    # An output folder that cannot be created.
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    assert "file.txt" in _fails(capsys, "--checkpoint", ck, "--input", imgs, "--output", blocker / "o", *size)
    # --ply without a camera.
    assert "--intrinsics" in _fails(capsys, "--checkpoint", ck, "--input", imgs, "--output", out, "--ply", *size)
    # The video-only outputs asked of images.
    assert "--npy" in _fails(capsys, "--checkpoint", ck, "--input", imgs, "--output", out, "--npy", *size)
    assert "--side-by-side" in _fails(capsys, "--checkpoint", ck, "--input", imgs, "--output", out,
                                      "--side-by-side", *size)
    assert not out.exists()


def test_png16_saturates_and_zeroes_non_finite():
    d = np.array([[0.0005, 1.2344, 70.0, np.nan]], np.float32)
    np.testing.assert_array_equal(infer.depth_to_png16(d), [[1, 1234, 65535, 0]])


def test_checkpoint_metadata_roundtrip(setup):
    meta = json.loads((setup["ckpt"] / "borejax.json").read_text())
    assert meta["model"] == "depthnet"


@slow()  # two `python -m borejax.infer` processes
def test_command_line_keeps_the_compiled_forward_in_the_cache(setup, tmp_path):
    """`python -m borejax.infer` stores its compiled forward in BOREJAX_JAX_CACHE; run again, it
    loads it (the cache unchanged) and writes the same depth."""
    cache = tmp_path / "cache"
    env = {**{k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}, "BOREJAX_JAX_CACHE": str(cache),
           "PYTHONPATH": str(pathlib.Path(__file__).resolve().parents[1]) + os.pathsep + os.environ.get("PYTHONPATH", "")}

    def run(out: pathlib.Path) -> bytes:
        cmd = [sys.executable, "-m", "borejax.infer", "--checkpoint", str(setup["ckpt"]), "--input",
               str(setup["imgs"] / "im0.png"), "--output", str(out), "--height", str(H), "--width", str(W),
               "--no-progress"]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        return (out / "im0_depth.npy").read_bytes()

    def entries() -> dict:
        return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in cache.iterdir()}

    first = run(tmp_path / "a")
    stored = entries()
    assert any(name.startswith("jit_apply") for name in stored), stored
    assert run(tmp_path / "b") == first
    assert entries() == stored
