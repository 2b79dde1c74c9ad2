"""borejax.metrics: parity with SC-Depth's compute_errors (golden/metrics_sc_depth.npz) and the
iBims-1 v0.9 depth boundary error (golden/dbe_ibims.npz), plus hand-checked behaviour.

Tolerances: depth metrics 1e-5 relative (measured <= 1.4e-7: float32 summation order);
DBE distances on the stored predicted edges 1e-12 (same float64 arithmetic); the whole DBE
pipeline 1e-9 (the Canny edges come out identical with scikit-image 0.26.0).
"""

import numpy as np
import pytest

from borejax import metrics as M


@pytest.fixture(scope="module")
def md(golden):
    return golden("metrics_sc_depth.npz")


@pytest.fixture(scope="module")
def dbe(golden):
    return golden("dbe_ibims.npz")


@pytest.mark.parametrize("case,dataset", [("nyu", "nyu"), ("nyu_fullres", "nyu"), ("kitti", "kitti")])
def test_depth_errors_match_fixture(md, case, dataset):
    pred = np.transpose(md[case + "_pred"], (0, 2, 3, 1))  # NCHW fixture → (B, h, w, 1)
    result = M.depth_errors(md[case + "_gt"], pred, dataset)
    assert list(result) == list(M.METRIC_NAMES)
    np.testing.assert_allclose([result[k] for k in M.METRIC_NAMES], md[case + "_errors"], rtol=1e-5, atol=0)


def test_resize_bilinear_matches_half_pixel_convention():
    x = np.array([[[0.0, 1.0]]], np.float32)  # (1, 1, 2)
    out = M.resize_bilinear(x, 1, 4)
    np.testing.assert_allclose(out[0, 0], [0.0, 0.25, 0.75, 1.0])
    # Downsampling 4 → 2 averages neighbours (centres at 0.5 and 2.5).
    np.testing.assert_allclose(M.resize_bilinear(np.arange(4.0, dtype=np.float32)[None, None], 1, 2)[0, 0], [0.5, 2.5])
    # A ramp in both axes stays a ramp; the output size is what was asked.
    ramp = np.add.outer(np.arange(4.0), 10 * np.arange(5.0)).astype(np.float32)[None]
    out = M.resize_bilinear(ramp, 8, 10)
    assert out.shape == (1, 8, 10) and out.dtype == np.float32
    np.testing.assert_allclose(np.diff(out[0, 2:6, 3]), 0.5, atol=1e-6)


def test_median_scaling_and_lower_median():
    assert M._lower_median(np.array([4.0, 1.0, 3.0, 2.0], np.float32)) == 2.0
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 9.0, (2, 48, 64)).astype(np.float32)
    pred = (gt * 3.0)[..., None]
    scaled = M.depth_errors(gt, pred, "other", max_depth=100.0)
    assert scaled["abs_rel"] < 1e-6 and scaled["a1"] == 1.0
    raw = M.depth_errors(gt, pred, "other", median_scaling=False, max_depth=100.0)
    assert raw["abs_rel"] == pytest.approx(2.0, rel=1e-5) and raw["a1"] == 0.0


def test_crops_caps_and_invalid_pixels():
    gt = np.full((1, 480, 640), 5.0, np.float32)
    pred = np.full((1, 480, 640, 1), 5.0, np.float32)
    pred[0, :45] = 1.0  # outside the NYU crop: ignored there, counted without a crop
    assert M.depth_errors(gt, pred, "nyu", median_scaling=False)["a1"] == 1.0
    assert M.depth_errors(gt, pred, "other", median_scaling=False)["a1"] < 1.0
    assert M.eval_crop("kitti", 375, 1242).sum() == (int(0.99189189 * 375) - int(0.40810811 * 375)) * (
        int(0.96405229 * 1242) - int(0.03594771 * 1242)
    )
    gt2 = gt.copy()
    gt2[0, 100:200] = 0.0  # invalid
    gt2[0, 200:220] = 20.0  # above the NYU cap
    pred2 = pred.copy()
    pred2[0, 100:220] = 1.0
    assert M.depth_errors(gt2, pred2, "nyu", median_scaling=False)["a1"] == 1.0
    assert M.depth_errors(gt2, pred2, "other", median_scaling=False, max_depth=30.0)["a1"] < 1.0


def test_images_without_valid_ground_truth_are_left_out():
    rng = np.random.default_rng(1)
    gt = rng.uniform(1.0, 8.0, (2, 32, 40)).astype(np.float32)
    pred = rng.uniform(1.0, 8.0, (2, 32, 40, 1)).astype(np.float32)
    one = M.depth_errors(gt[:1], pred[:1], "other")
    gt[1] = 0.0
    per_image = M.depth_errors_per_image(gt, pred, "other")
    assert np.isnan(per_image[1]).all() and np.isfinite(per_image[0]).all()
    both = M.depth_errors(gt, pred, "other")
    assert both == pytest.approx(one)
    assert all(np.isnan(v) for v in M.depth_errors(np.zeros_like(gt), pred, "other").values())


def test_depth_errors_shape_errors():
    with pytest.raises(ValueError, match="pred"):
        M.depth_errors(np.ones((2, 8, 8)), np.ones((2, 8, 8, 3)), "nyu")
    with pytest.raises(ValueError, match=r"\(2, 8, 8\).*\(3, 8, 8\)"):
        M.depth_errors(np.ones((2, 8, 8)), np.ones((3, 8, 8, 1)), "nyu")


def test_depth_boundary_error_matches_fixture(dbe):
    for i in range(int(dbe["n"])):
        edges_gt, pred = dbe[f"edges_gt_{i}"], dbe[f"pred_{i}"]
        acc, comp = M.depth_boundary_error(edges_gt, pred)
        if not edges_gt.any():
            assert np.isnan(acc) and np.isnan(comp) and np.isnan(dbe["dbe_acc"][i])
            continue
        np.testing.assert_array_equal(M.edges_from_depth(pred), dbe[f"edges_est_{i}"])
        acc_e, comp_e = M.boundary_error_from_edges(edges_gt, dbe[f"edges_est_{i}"])
        np.testing.assert_allclose([acc_e, comp_e], [dbe["dbe_acc"][i], dbe["dbe_comp"][i]], rtol=1e-12)
        np.testing.assert_allclose([acc, comp], [dbe["dbe_acc"][i], dbe["dbe_comp"][i]], rtol=1e-9)
    assert np.isnan(dbe["dbe_acc"]).sum() == 1  # the fixture does have the no-edge case


def test_boundary_error_hand_values():
    edges_gt = np.zeros((20, 20), bool)
    edges_gt[:, 10] = True
    assert M.boundary_error_from_edges(edges_gt, edges_gt) == (0.0, 0.0)
    shifted = np.roll(edges_gt, 2, axis=1)  # every predicted edge 2 px from the GT edge
    acc, comp = M.boundary_error_from_edges(edges_gt, shifted)
    assert acc == pytest.approx(2.0) and comp == pytest.approx(2.0)
    far = np.zeros_like(edges_gt)
    far[:, 0] = True  # 10 px away: outside the (< 10 px) neighbourhood, so accuracy has no edges
    assert M.boundary_error_from_edges(edges_gt, far) == (10.0, 10.0)
    assert all(np.isnan(v) for v in M.boundary_error_from_edges(np.zeros_like(edges_gt), edges_gt))


def test_edges_from_depth_finds_a_step_and_ignores_invalid_pixels():
    depth = np.full((40, 60), 2.0, np.float32)
    depth[:, 30:] = 5.0
    edges = M.edges_from_depth(depth)
    cols = np.nonzero(edges.any(axis=0))[0]
    assert edges.sum() > 30 and set(cols) <= {29, 30}
    holed = depth.copy()
    holed[10:20, 5:15] = 0.0  # invalid ground truth must not create a boundary of its own
    assert not M.edges_from_depth(holed)[:, :20].any()
    assert not M.edges_from_depth(np.full((40, 60), 3.0, np.float32)).any()
    with pytest.raises(ValueError, match=r"\(2, 40, 60\)"):
        M.edges_from_depth(np.ones((2, 40, 60)))
    with pytest.raises(ValueError, match=r"\(40, 60\).*\(40, 61\)"):
        M.depth_boundary_error(edges, np.ones((40, 61)))


def test_format_table():
    row = {k: 0.1 * i for i, k in enumerate(M.METRIC_NAMES)}
    text = M.format_table(row)
    lines = text.splitlines()
    assert len(lines) == 2 and lines[0].split() == list(M.METRIC_NAMES)
    assert lines[1].split()[1] == "0.1000"
    many = M.format_table({"nyu": row, "ibims": {"abs_rel": 0.2, "dbe_acc": 1.5, "dbe_comp": 3.25}})
    lines = many.splitlines()
    assert lines[0].split() == list(M.METRIC_NAMES) + ["dbe_acc", "dbe_comp"]
    assert lines[2].split()[0] == "ibims" and "-" in lines[2].split() and "3.2500" in lines[2]
