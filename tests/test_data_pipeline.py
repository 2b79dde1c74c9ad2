"""borejax.data.transforms / pipeline: K updates, deterministic resumable sharded batches, workers."""

import os
import pathlib
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from borejax.data import DataError, synthetic, transforms
from borejax.data.pipeline import TrainLoader, eval_batches

REPO = pathlib.Path(__file__).resolve().parents[1]
H, W = 24, 32  # stored size of the test dataset
NET_H, NET_W = 16, 24


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    cfg = synthetic.SyntheticConfig(scenes=3, val_scenes=1, test_scenes=1, frames=6, test_frames=3, height=H,
                                    width=W, supersample=1, seed=7)
    return synthetic.generate(tmp_path_factory.mktemp("data") / "synth", cfg, workers=1, progress=False)


def _loader(root, **kw):
    args = dict(height=NET_H, width=NET_W, batch_size=4, seed=0, num_workers=0, with_labels=True)
    args.update(kw)
    return TrainLoader(root, **args)


# ----------------------------------------------------------------------------------------------
# transforms


def _blob_image(h, w, u, v, sigma=3.0):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    g = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2))
    return np.repeat((g * 255.0)[:, :, None], 3, axis=2)


def _centroid(img):
    g = img[:, :, 0].astype(np.float64)
    g = np.where(g > 0.05 * g.max(), g, 0.0)
    yy, xx = np.mgrid[0 : g.shape[0], 0 : g.shape[1]]
    return (g * xx).sum() / g.sum(), (g * yy).sum() / g.sum()


@pytest.mark.parametrize("out_hw,aug", [
    ((48, 64), transforms.Augment(1.0, 1.0, 0.0, 0.0, False)),   # plain downscale
    ((48, 64), transforms.Augment(1.12, 1.05, 0.3, 0.8, False)),  # scale + crop
    ((48, 64), transforms.Augment(1.08, 1.14, 1.0, 0.0, True)),   # scale + crop + flip
    ((90, 120), transforms.Augment(1.1, 1.1, 0.5, 0.5, True)),    # upscale path
])
def test_K_update_projects_known_point(out_hw, aug):
    """A 3-D point drawn as a blob where K projects it lands where the updated K projects it (a
    flipped image is the view of the mirrored scene, so there the point is (-x, y, z))."""
    K = np.array([[70.0, 0.0, 39.3], [0.0, 65.0, 28.7], [0.0, 0.0, 1.0]])
    X = np.array([0.12, -0.05, 2.0])
    u, v = (K @ X)[:2] / X[2]
    img = _blob_image(60, 80, u, v).astype(np.float32)
    (out,), K2, _ = transforms.transform_sample([img], K, *out_hw, aug)
    assert out.shape[:2] == out_hw
    X2 = X * np.array([-1.0, 1.0, 1.0]) if aug.flip else X
    u2, v2 = (K2 @ X2)[:2] / X2[2]
    cu, cv = _centroid(out)
    assert abs(cu - u2) < 0.04 and abs(cv - v2) < 0.04, (cu, u2, cv, v2)


def test_flip_and_nearest():
    K = np.array([[10.0, 0.5, 3.0], [0.0, 10.0, 2.0], [0.0, 0.0, 1.0]])
    Kf = transforms.flip_intrinsics(K, 20)
    assert Kf[0, 2] == 16.0 and Kf[0, 1] == -0.5  # cx -> W - 1 - cx
    labels = np.random.default_rng(0).integers(0, 5, (30, 40)).astype(np.uint8)
    depth = np.random.default_rng(1).uniform(1, 2, (30, 40)).astype(np.float32)
    img = np.zeros((30, 40, 3), np.uint8)
    _, _, (lab2, dep2) = transforms.transform_sample([img], K, 17, 23, transforms.Augment(1.1, 1.1, 0.5, 0.5, True),
                                                     [labels, depth])
    assert lab2.shape == (17, 23) and set(np.unique(lab2)) <= set(range(5))
    assert np.isin(dep2, depth).all()  # nearest: no new (interpolated) values
    with pytest.raises(ValueError, match="share one size"):
        transforms.transform_sample([img], K, 8, 8, None, [labels[:10]])


def test_sample_augment_ranges():
    rng = np.random.default_rng(0)
    augs = [transforms.sample_augment(rng) for _ in range(200)]
    assert all(1.0 <= a.scale_x <= 1.15 and 1.0 <= a.scale_y <= 1.15 for a in augs)
    assert 60 < sum(a.flip for a in augs) < 140


# ----------------------------------------------------------------------------------------------
# TrainLoader


def test_batch_contents(root):
    loader = _loader(root)
    assert loader.num_samples == 3 * 4 and loader.steps_per_epoch == 3 and loader.num_classes == synthetic.NUM_CLASSES
    b = loader.batch(0)
    assert b["tgt_img"].shape == (4, NET_H, NET_W, 3) and b["tgt_img"].dtype == np.float32
    assert b["ref_imgs"].shape == (4, 2, NET_H, NET_W, 3)
    assert b["K"].shape == (4, 3, 3) and b["K"].dtype == np.float32
    assert b["pseudo_depth"].shape == (4, NET_H, NET_W, 1) and b["pseudo_depth"].min() > 0
    assert b["label"].shape == (4, NET_H, NET_W) and b["label"].dtype == np.int32
    assert 0.0 <= b["tgt_img"].min() and b["tgt_img"].max() <= 1.0
    assert b["label"].max() < synthetic.NUM_CLASSES
    # Without augmentation K is the stored K scaled to the network size.
    plain = _loader(root, augment=False, with_labels=False).batch(0)
    assert "label" not in plain
    K0 = np.loadtxt(root / "training" / "scene_000" / "cam.txt")
    np.testing.assert_allclose(plain["K"][0], transforms.scale_intrinsics(K0, NET_W / W, NET_H / H), rtol=1e-6)


def test_batch_is_pure_function_of_seed_and_step(root):
    a, b = _loader(root), _loader(root)
    for step in (0, 4, 11):
        x, y = a.batch(step), b.batch(step)
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    other = _loader(root, seed=1).batch(4)
    assert not np.array_equal(other["tgt_img"], a.batch(4)["tgt_img"])
    # One epoch visits every sample once, in a seeded per-epoch order.
    epoch0 = np.concatenate([a.batch_indices(s) for s in range(3)])
    assert sorted(epoch0.tolist()) == list(range(12))
    epoch1 = np.concatenate([a.batch_indices(s) for s in range(3, 6)])
    assert sorted(epoch1.tolist()) == list(range(12)) and not np.array_equal(epoch0, epoch1)
    # Augmentation varies between samples (flips change the principal point).
    ks = np.concatenate([a.batch(s)["K"][:, 0, 2] for s in range(3)])
    assert len(np.unique(np.round(ks, 3))) > 3


def test_pseudo_depth_nearest_values(root):
    """Augmented pseudo depth holds only values of the stored map (nearest resize, no mixing)."""
    from borejax.data import folders

    loader = _loader(root)
    b = loader.batch(2)
    for j, idx in enumerate(loader.batch_indices(2)):
        scene_i, tgt = loader.samples[idx][:2]
        stored = folders.read_pseudo_depth(loader.scenes[scene_i], int(tgt))
        assert np.isin(b["pseudo_depth"][j, ..., 0], stored).all()


def test_sharding_splits_global_batch(root):
    full = _loader(root)
    shards = [_loader(root, shard_index=i, shard_count=2) for i in range(2)]
    assert shards[0].local_batch_size == 2
    for step in (0, 5):
        parts = [s.batch(step) for s in shards]
        assert set(shards[0].batch_indices(step)).isdisjoint(shards[1].batch_indices(step))
        want = full.batch(step)
        for k in want:
            np.testing.assert_array_equal(np.concatenate([p[k] for p in parts]), want[k])
    with pytest.raises(DataError, match="multiple of shard_count"):
        _loader(root, batch_size=3, shard_count=2)
    with pytest.raises(DataError, match="fewer than one batch"):
        _loader(root, batch_size=16)


def test_iterate_workers_and_resume(root):
    loader = _loader(root, num_workers=2)
    got = list(loader.iterate(4, 8))
    assert len(got) == 4
    ref = _loader(root)
    for i, batch in enumerate(got):
        want = ref.batch(4 + i)
        for k in want:
            np.testing.assert_array_equal(batch[k], want[k])
    # In-process iteration is the same stream; an open-ended iterator resumes at its start step.
    it = ref.iterate(6)
    np.testing.assert_array_equal(next(it)["tgt_img"], got[2]["tgt_img"])
    np.testing.assert_array_equal(next(it)["tgt_img"], got[3]["tgt_img"])
    it.close()


class _DyingLoader(TrainLoader):
    """Its worker process exits while loading batch 2 (what the kernel's OOM killer does)."""

    def batch(self, step):
        if step == 2:
            os._exit(3)
        return super().batch(step)


class _StallingLoader(TrainLoader):
    def batch(self, step):
        if step == 1:
            time.sleep(30)
        return super().batch(step)


def test_iterate_reports_dead_or_stalled_worker(root):
    args = dict(height=NET_H, width=NET_W, batch_size=4, seed=0, num_workers=2)
    with pytest.raises(DataError, match="worker process died while loading batch"):
        list(_DyingLoader(root, **args).iterate(0, 4))
    t0 = time.monotonic()
    with pytest.raises(DataError, match="batch 1 not ready after 2 s"):
        list(_StallingLoader(root, worker_timeout=2, **args).iterate(0, 4))
    assert time.monotonic() - t0 < 20  # the stalled worker is stopped, not waited for


def test_eval_batches_val_and_test(root):
    val = list(eval_batches(root, "val", height=NET_H, width=NET_W, batch_size=4))
    assert [len(b["name"]) for b in val] == [4, 2] and val[0]["name"][0] == "scene_003/000000"
    assert val[0]["img"].shape == (4, NET_H, NET_W, 3) and val[0]["depth"].shape == (4, H, W)
    gt = cv2.imread(str(root / "training" / "scene_003" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED) / 5000.0
    np.testing.assert_allclose(val[0]["depth"][0], gt, rtol=1e-6)
    test = list(eval_batches(root, "test", height=NET_H, width=NET_W, batch_size=8))
    assert len(test) == 1 and test[0]["depth"].shape == (3, H, W) and test[0]["depth"].min() > 0.1


def test_data_package_never_imports_jax():
    code = ("import sys; import borejax.data, borejax.data.synthetic, borejax.data.folders, borejax.data.testsets, "
            "borejax.data.transforms, borejax.data.pipeline, borejax.data.io; "
            "print(sorted(m for m in sys.modules if m == 'jax' or m.startswith(('jax.', 'flax', 'jaxlib'))))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
