"""borejax.data.synthetic: layout, determinism, exact geometry, pseudo depth, default-dataset cache."""

import filecmp
import os
import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pytest

from borejax.data import DataError
from borejax.data import render, rooms
from borejax.data import synthetic as S

REPO = pathlib.Path(__file__).resolve().parents[1]
CLI_ARGS = ["--scenes", "3", "--frames", "12", "--height", "128", "--width", "160", "--seed", "3"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The issue's reference command, run once as a subprocess (2 worker processes)."""
    out = tmp_path_factory.mktemp("synth") / "a"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "borejax.data.synthetic", "--output", str(out), *CLI_ARGS,
                           "--no-progress"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return out


def _rgb(path):
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[:, :, ::-1].astype(np.float64) / 255.0


def _depth(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64) / S.DEPTH_PNG_SCALE


def test_layout(dataset):
    train = (dataset / "training" / "train.txt").read_text().split()
    val = (dataset / "training" / "val.txt").read_text().split()
    assert train == ["scene_000", "scene_001", "scene_002"] and val == ["scene_003", "scene_004"]
    assert (dataset / ".complete").is_file()
    assert (dataset / "classes.txt").read_text().split() == list(rooms.CLASS_NAMES)
    for name in train + val:
        scene = dataset / "training" / name
        frames = sorted(scene.glob("*.png"))
        assert len(frames) == 12
        for sub in ("depth", "label", "pseudo_depth"):
            assert sorted(p.name for p in (scene / sub).glob("*.png")) == [p.name for p in frames]
        K = np.loadtxt(scene / "cam.txt")
        np.testing.assert_allclose(K, rooms.nyu_like_intrinsics(128, 160), rtol=1e-8)
        poses = np.loadtxt(scene / "poses.txt")
        assert poses.shape == (12, 12)
        rot = poses.reshape(12, 3, 4)[:, :, :3]
        np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (12, 3, 3)), atol=1e-7)
        scales = (scene / "pseudo_depth" / "scale.txt").read_text().split()
        assert scales[0::2] == [p.name for p in frames]
        img = cv2.imread(str(frames[0]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (128, 160, 3) and img.dtype == np.uint8
        d = cv2.imread(str(scene / "depth" / frames[0].name), cv2.IMREAD_UNCHANGED)
        assert d.dtype == np.uint16 and d.shape == (128, 160)
        assert 0.1 < d.min() / S.DEPTH_PNG_SCALE and d.max() / S.DEPTH_PNG_SCALE < 13.0
    color = sorted((dataset / "testing" / "color").glob("*.png"))
    depth = sorted((dataset / "testing" / "depth").glob("*.png"))
    assert len(color) == 40 and [p.name for p in color] == [p.name for p in depth]


def test_same_seed_byte_identical(dataset, tmp_path):
    """In-process, one worker, versus the fixture's subprocess with two workers: same bytes."""
    out = tmp_path / "b"
    assert S.main(["--output", str(out), *CLI_ARGS, "--workers", "1", "--no-progress"]) == 0
    files_a = sorted(p.relative_to(dataset) for p in dataset.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 300
    for rel in files_a:
        assert filecmp.cmp(dataset / rel, out / rel, shallow=False), rel
    # A different seed really changes the content.
    other = rooms.make_scene((4, 0, 0), 12)
    same = rooms.make_scene((3, 0, 0), 12)
    assert not np.allclose(other.c2w, same.c2w)


def test_pose_convention_matches_golden(golden):
    """euler_pose_matrix is the lineage's pose_vec2mat (R = Rx·Ry·Rz); pose_vector inverts it."""
    g = golden("losses_sc_depth.npz")
    mats = rooms.euler_pose_matrix(g["pose_0"].astype(np.float64))
    np.testing.assert_allclose(mats, g["warp_pose_mat"], atol=2e-7)
    for vec in g["pose_0"].astype(np.float64):
        np.testing.assert_allclose(rooms.pose_vector(rooms.euler_pose_matrix(vec)), vec, atol=1e-12)


def _warp_numpy(K, depth_t, img_r, depth_r, T):
    """Target pixels back-projected with depth_t, moved by T (tgt -> ref), sampled in the reference."""
    h, w = depth_t.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * depth_t, (v - K[1, 2]) / K[1, 1] * depth_t, depth_t], -1)
    pts = pts @ T[:3, :3].T + T[:3, 3]
    pu = K[0, 0] * pts[..., 0] / pts[..., 2] + K[0, 2]
    pv = K[1, 1] * pts[..., 1] / pts[..., 2] + K[1, 2]
    x0, y0 = np.floor(pu).astype(int), np.floor(pv).astype(int)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1) & (pts[..., 2] > 0)
    x0c, y0c = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
    fx, fy = (pu - x0c)[..., None], (pv - y0c)[..., None]
    warped = ((1 - fx) * (1 - fy) * img_r[y0c, x0c] + fx * (1 - fy) * img_r[y0c, x0c + 1]
              + (1 - fx) * fy * img_r[y0c + 1, x0c] + fx * fy * img_r[y0c + 1, x0c + 1])
    near_depth = depth_r[np.clip(np.round(pv).astype(int), 0, h - 1), np.clip(np.round(pu).astype(int), 0, w - 1)]
    visible = inside & (np.abs(near_depth - pts[..., 2]) < 0.03 * pts[..., 2])
    return warped, visible, pts[..., 2]


@pytest.mark.parametrize("scene,t", [("scene_000", 3), ("scene_002", 8), ("scene_004", 5)])
def test_warp_with_gt_reproduces_target(dataset, scene, t):
    """Frame t+1 (and t-1) warped into t with GT depth and GT relative pose matches frame t where
    visible: the photometric signal the trainer learns from is exact."""
    folder = dataset / "training" / scene
    K = np.loadtxt(folder / "cam.txt")
    poses = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    img_t, depth_t = _rgb(folder / f"{t:06d}.png"), _depth(folder / "depth" / f"{t:06d}.png")
    for r in (t + 1, t - 1):
        img_r, depth_r = _rgb(folder / f"{r:06d}.png"), _depth(folder / "depth" / f"{r:06d}.png")
        T = rooms.relative_pose(poses[t], poses[r])
        assert 0.03 < np.linalg.norm(T[:3, 3]) < 0.12  # NYU-like baseline between frames
        warped, visible, _ = _warp_numpy(K, depth_t, img_r, depth_r, T)
        assert visible.mean() > 0.75  # most pixels stay visible
        err = np.abs(warped - img_t).mean(-1)[visible].mean()
        no_motion = np.abs(img_r - img_t).mean(-1)[visible].mean()
        assert err < 0.012, err
        assert err < 0.2 * no_motion, (err, no_motion)  # and the textures make the match informative


def test_gt_warp_matches_geometry_module(dataset):
    """The same warp through borejax.geometry.inverse_warp with the pose vector of the data: the
    data's pose convention is the one the losses use."""
    jnp = pytest.importorskip("jax.numpy")
    from borejax import geometry

    folder = dataset / "training" / "scene_001"
    K = np.loadtxt(folder / "cam.txt")
    poses = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    t, r = 6, 7
    img_t, depth_t = _rgb(folder / f"{t:06d}.png"), _depth(folder / "depth" / f"{t:06d}.png")
    img_r, depth_r = _rgb(folder / f"{r:06d}.png"), _depth(folder / "depth" / f"{r:06d}.png")
    vec = rooms.pose_vector(rooms.relative_pose(poses[t], poses[r]))
    warped, proj_depth, comp_depth, valid = geometry.inverse_warp(
        jnp.asarray(img_r[None], jnp.float32), jnp.asarray(depth_t[None, :, :, None], jnp.float32),
        jnp.asarray(depth_r[None, :, :, None], jnp.float32), jnp.asarray(vec[None], jnp.float32),
        jnp.asarray(K[None], jnp.float32), sampling="exact")
    warped, proj_depth, comp_depth = np.asarray(warped[0]), np.asarray(proj_depth[0, ..., 0]), np.asarray(comp_depth[0, ..., 0])
    ref_warp, visible, ref_z = _warp_numpy(K, depth_t, img_r, depth_r, rooms.relative_pose(poses[t], poses[r]))
    np.testing.assert_allclose(comp_depth, ref_z, rtol=1e-4)
    both = visible & (np.asarray(valid[0, ..., 0]) > 0)
    assert both.mean() > 0.75
    np.testing.assert_allclose(warped[both], ref_warp[both], atol=2e-4)
    assert np.abs(warped - img_t).mean(-1)[both].mean() < 0.012
    # Projected reference depth agrees with the computed depth where visible (static scene).
    assert np.median(np.abs(proj_depth[both] / comp_depth[both] - 1)) < 0.01


def test_pseudo_depth_distorted_but_sharp(dataset):
    folder = dataset / "training" / "scene_000"
    scales = dict(zip(*[iter((folder / "pseudo_depth" / "scale.txt").read_text().split())] * 2))
    ratios = []
    for f in (0, 5, 11):
        name = f"{f:06d}.png"
        gt = _depth(folder / "depth" / name)
        pseudo = cv2.imread(str(folder / "pseudo_depth" / name), cv2.IMREAD_UNCHANGED).astype(np.float64) * float(scales[name])
        assert pseudo.min() > 0
        # Up to an affine map in disparity, pseudo depth is the truth times a bounded smooth warp ...
        d_gt, d_ps = 1 / gt.ravel(), 1 / pseudo.ravel()
        A = np.stack([d_gt, np.ones_like(d_gt)], 1)
        coef, *_ = np.linalg.lstsq(A, d_ps, rcond=None)
        rel = np.abs(A @ coef / d_ps - 1)
        assert coef[0] > 0 and np.median(rel) < 0.1 and rel.max() < 0.5
        # ... and not the truth itself: the smooth warp is there.
        assert np.median(rel) > 0.005
        ratios.append(np.median(pseudo / gt))
        # Boundaries stay sharp: where GT jumps between neighbouring pixels, pseudo jumps there too.
        g_jump = np.abs(np.diff(np.log(gt), axis=1))
        p_jump = np.abs(np.diff(np.log(pseudo), axis=1))
        edges = g_jump > 0.2
        assert edges.sum() > 20
        assert np.mean(p_jump[edges] > 0.05) > 0.95
        assert np.median(p_jump[g_jump < 0.01]) < 0.01
    assert np.ptp(np.log(ratios)) > 0.05  # a different unknown scale per frame


def test_labels(dataset):
    seen = set()
    for scene in ("scene_000", "scene_001", "scene_002", "scene_003", "scene_004"):
        for f in (0, 11):
            lab = cv2.imread(str(dataset / "training" / scene / "label" / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert lab.dtype == np.uint8 and lab.max() < S.NUM_CLASSES
            seen |= set(np.unique(lab).tolist())
    assert len(seen) >= 6, seen


def test_render_is_view_consistent_for_static_camera():
    """Rendering the same pose twice is bit-identical; the frame is textured and in front of the camera."""
    scene = rooms.make_scene((0, 0, 5), 4)
    K = rooms.nyu_like_intrinsics(24, 30)
    a = render.render_frame(scene, scene.c2w[1], K, 24, 30)
    b = render.render_frame(scene, scene.c2w[1], K, 24, 30)
    for k in a:
        assert np.array_equal(a[k], b[k])
    assert a["depth"].min() > 0.1 and a["rgb"].std() > 3


_TINY = S.SyntheticConfig(scenes=1, val_scenes=1, test_scenes=1, frames=3, test_frames=2, height=16, width=20)


def test_ensure_default_dataset_cache(tmp_path, monkeypatch, capsys):
    root = tmp_path / "cache" / "synth"
    got = S.ensure_default_dataset(root, config=_TINY, progress=False)
    assert got == root and (root / ".complete").is_file()
    assert str(root) in capsys.readouterr().err  # the path is printed
    stamp = (root / "training" / "scene_000" / "000000.png").stat().st_mtime_ns
    S.ensure_default_dataset(root, config=_TINY, progress=False)
    assert (root / "training" / "scene_000" / "000000.png").stat().st_mtime_ns == stamp  # reused
    # A partial cache (no marker) is rendered again.
    (root / ".complete").unlink()
    (root / "training" / "scene_000" / "000001.png").unlink()
    S.ensure_default_dataset(root, config=_TINY, progress=False)
    assert (root / ".complete").is_file() and (root / "training" / "scene_000" / "000001.png").is_file()
    # The environment variable picks the folder when no argument is given.
    env_root = tmp_path / "from_env"
    monkeypatch.setenv(S.ENV_VAR, str(env_root))
    assert S.default_cache_dir() == env_root
    assert S.ensure_default_dataset(config=_TINY, progress=False) == env_root
    assert (env_root / ".complete").is_file()
    # A folder that is not ours is never deleted.
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "precious.txt").write_text("x")
    with pytest.raises(DataError, match="not a borejax synthetic dataset"):
        S.ensure_default_dataset(foreign, config=_TINY, progress=False)
    assert (foreign / "precious.txt").is_file()
    assert not list(tmp_path.glob("**/*.partial"))  # no temporary folders left behind


def test_stale_partial_folders_are_removed_and_a_held_lock_is_announced(tmp_path):
    """A killed render leaves its temporary folder beside the cache: the next render (holding the
    lock, so no other render is running) removes it, and no other folder. A second process waits
    for the lock and says so."""
    import fcntl

    root = tmp_path / "synth"
    stale = tmp_path / ".synth.k1ll3d_x.partial"
    other = tmp_path / ".synth-0123456789.abcdefgh.partial"  # another dataset's (the smoke set's)
    for d in (stale, other):
        (d / "training").mkdir(parents=True)
    script = ("from borejax.data import synthetic as S\n"
              f"S.ensure_default_dataset({str(root)!r}, config=S.{_TINY!r}, progress=False)\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    with open(tmp_path / ".synth.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
        line = proc.stderr.readline()
        assert "waiting for another process" in line and str(tmp_path / ".synth.lock") in line
        assert proc.poll() is None and not root.exists()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert (root / ".complete").is_file()
    assert not stale.exists() and other.is_dir()


def test_rendering_from_a_scripts_top_level_fails_instead_of_hanging(tmp_path):
    """The spawned render workers import the calling script again; one that renders at its top
    level (no `if __name__ == "__main__":`) would hang for ever, its workers waiting on the
    parent's lock or failing and being replaced. Instead the run stops with the fix in its message
    and leaves no folder behind."""
    root = tmp_path / "synth"
    script = tmp_path / "unguarded.py"
    script.write_text("from borejax.data import synthetic as S\n"
                      f"S.ensure_default_dataset({str(root)!r}, config=S.{_TINY!r}, progress=False)\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode != 0
    assert 'if __name__ == "__main__":' in proc.stderr.splitlines()[-1], proc.stderr[-2000:]
    assert "BrokenProcessPool" in proc.stderr  # the parent saw its workers die
    assert not root.exists() and not list(tmp_path.glob(".synth.*.partial"))


def test_cli_errors(tmp_path):
    with pytest.raises(SystemExit):
        S.main(["--output", str(tmp_path / "x"), "--frames", "2", "--no-progress"])
    (tmp_path / "exists").mkdir()
    with pytest.raises(SystemExit):
        S.main(["--output", str(tmp_path / "exists"), "--scenes", "1", "--frames", "3", "--no-progress"])


def test_training_config_names_the_default_dataset():
    """base_config's data.synthetic is the built-in set, field for field: the trainer keeps it at
    the plain cache path (train.dataset_root), not beside it under a hash."""
    from borejax.config import base_config

    assert S.SyntheticConfig(**dict(base_config().data.synthetic)) == S.BUILTIN != S.SyntheticConfig()
