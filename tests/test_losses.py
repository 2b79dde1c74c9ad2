"""borejax.losses: parity with SC-DepthV3 (golden/losses_sc_depth.npz), known values, gradients,
NaN safety, shape errors and compilation counts.

Tolerances against the fixture (relative to the largest reference value unless stated):

- SSIM map, smoothness, normal L1, photo loss, ranking losses: 1e-5 (measured <= 6.4e-6).
- Maps that go through the inverse warp (pairwise diff_img / diff_color / diff_depth): max error
  5e-4, 99th percentile 2e-5. The warp's float32 sampling error is intrinsic (see
  tests/test_geometry.py: the fixture itself is 5.7e-5 / 5.5e-5 off exact arithmetic); diff_img
  adds SSIM over the warped image and diff_depth a ratio of warped depths (measured 2.7e-4 and
  3.6e-4 max, ~2e-5 at the 99th percentile of diff_depth, whose values near the image border
  divide depth differences by small sums).
- Geometry loss: 3e-5 relative (measured 8e-6; it averages the warped depths above).
- Masks: equal except for auto-mask near-ties (|warp error − identity error| ~1e-6), at most
  0.01% of the pixels (measured: none in the pairwise masks, 1 of 163840 in the dynamic mask).
- Normals: 1e-4 absolute (unit vectors; the fixture itself is 2.7e-5 off float64, ours 2.8e-5).
- The normal ranking replay in float64 (as the original computes) matches to 1e-12.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from borejax import losses as L
from tests.marks import group


def nhwc(a):
    return jnp.asarray(np.transpose(a, (0, 2, 3, 1)))


@pytest.fixture(scope="module")
def raw(golden):
    return golden("losses_sc_depth.npz")


@pytest.fixture(scope="module")
def fx(raw):
    out = {k: nhwc(raw[k]) for k in raw if raw[k].ndim == 4}
    for k in ("intrinsics", "pose_0", "pose_1", "pose_inv_0", "pose_inv_1"):
        out[k] = jnp.asarray(raw[k])
    return out


@pytest.fixture(scope="module")
def jitted():
    """One jit per function for the whole module."""
    return {
        "ssim": jax.jit(L.ssim),
        "pairwise": jax.jit(L.pairwise_loss, static_argnames=("use_ssim", "auto_mask", "dynamic_weight")),
        "pg": jax.jit(L.photo_and_geometry_loss),
        "normals": jax.jit(L.depth_to_normals),
        "nrl": jax.jit(L.normal_ranking_loss, static_argnames=("max_anchors",)),
        "mrl": jax.jit(L.mask_ranking_loss),
    }


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-30)


def assert_warp_map_close(ours, ref, max_tol=5e-4, bulk_tol=2e-5):
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    err = np.abs(ours - ref)
    scale = np.abs(ref).max()
    assert err.max() <= max_tol * scale, f"max error {err.max():.3g}"
    assert np.quantile(err, 0.99) <= bulk_tol * scale, f"99th-percentile error {np.quantile(err, 0.99):.3g}"


def assert_mask_close(ours, ref, max_fraction=1e-4):
    ours, ref = np.asarray(ours), np.asarray(ref)
    assert ours.shape == ref.shape
    differ = np.mean(np.abs(ours.astype(np.float64) - ref.astype(np.float64)) > 1e-4)
    assert differ <= max_fraction, f"{differ:.3g} of the pixels differ"


# ------------------------------------------------------------------------------ fixture parity


def test_ssim_matches_fixture(fx, jitted):
    out = jitted["ssim"](fx["ssim_x"], fx["ssim_y"])
    assert out.shape == fx["ssim_out"].shape
    assert rel_err(out, fx["ssim_out"]) < 1e-5


@pytest.mark.parametrize("prefix,flags", [
    ("pair_", {}),
    ("pair_noflags_", {"use_ssim": False, "auto_mask": False, "dynamic_weight": False}),
])  # fmt: skip
def test_pairwise_loss_matches_fixture(fx, jitted, prefix, flags):
    out = jitted["pairwise"](
        fx["tgt_img"], fx["ref_img_0"], fx["tgt_depth"], fx["ref_depth_0"], fx["pose_0"], fx["intrinsics"], **flags
    )
    diff_img, diff_color, diff_depth, valid = out
    for name, ours in (("diff_img", diff_img), ("diff_color", diff_color), ("diff_depth", diff_depth)):
        assert ours.shape == fx[prefix + name].shape, name
        assert_warp_map_close(ours, fx[prefix + name])
    assert_mask_close(valid, fx[prefix + "valid_mask"])


@pytest.fixture(scope="module")
def pg_out(fx, jitted):
    return jitted["pg"](
        fx["tgt_img"], [fx["ref_img_0"], fx["ref_img_1"]], fx["tgt_depth"], [fx["ref_depth_0"], fx["ref_depth_1"]],
        [fx["pose_0"], fx["pose_1"]], [fx["pose_inv_0"], fx["pose_inv_1"]], fx["intrinsics"],
    )  # fmt: skip


def test_photo_and_geometry_loss_matches_fixture(raw, fx, pg_out):
    photo, geometry, dynamic = pg_out
    assert abs(float(photo) / float(raw["pg_photo_loss"]) - 1) < 1e-5
    assert abs(float(geometry) / float(raw["pg_geometry_loss"]) - 1) < 3e-5
    assert dynamic.shape == fx["pg_dynamic_mask"].shape
    assert_mask_close(dynamic, fx["pg_dynamic_mask"])
    assert np.quantile(np.abs(np.asarray(dynamic) - np.asarray(fx["pg_dynamic_mask"])), 0.999) < 1e-5


def test_photo_and_geometry_loss_accepts_stacked_references():
    img, depth, K = _scene(b=2, h=12, w=14)
    refs = [jnp.flip(img, 1), jnp.flip(img, 2)]
    ref_depths = [depth * 1.1, depth * 0.9]
    poses = [jnp.full((2, 6), 0.01, jnp.float32), jnp.full((2, 6), -0.02, jnp.float32)]
    f = jax.jit(lambda *a: L.photo_and_geometry_loss(*a, min_pixels=0))
    as_lists = f(img, refs, depth, ref_depths, poses, poses, K)
    stack = lambda xs: jnp.stack(xs, axis=1)  # noqa: E731  (B, R, ...) as the data pipeline gives
    stacked = f(img, stack(refs), depth, stack(ref_depths), stack(poses), stack(poses), K)
    for a, b in zip(as_lists, stacked):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(as_lists[0]) > 0


def test_smooth_loss_matches_fixture(raw, fx):
    value = L.smooth_loss(fx["tgt_depth"], fx["tgt_img"])
    assert abs(float(value) / float(raw["smooth_loss"]) - 1) < 1e-5


def test_normals_and_normal_l1_match_fixture(raw, fx, jitted):
    tgt_normal = jitted["normals"](fx["tgt_depth"], fx["intrinsics"])
    pseudo_normal = jitted["normals"](fx["pseudo_depth"], fx["intrinsics"])
    np.testing.assert_allclose(np.asarray(tgt_normal), np.asarray(fx["tgt_normal"]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(pseudo_normal), np.asarray(fx["pseudo_normal"]), atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(tgt_normal), axis=-1), 1.0, atol=1e-5)
    value = L.normal_l1_loss(tgt_normal, pseudo_normal)
    assert abs(float(value) / float(raw["normal_l1_loss"]) - 1) < 1e-5


def test_normal_ranking_edge_maps_match_fixture(fx):
    maps = L.normal_ranking_edge_maps(fx["pseudo_depth"], fx["tgt_img"], fx["pseudo_normal"])
    for name in ("edges_img", "edges_normal", "edges_depth"):
        assert rel_err(maps[name], fx["nrl_" + name]) < 1e-6, name
    for name in ("thetas_img", "thetas_normal"):
        np.testing.assert_allclose(np.asarray(maps[name]), np.asarray(fx["nrl_" + name]), atol=1e-5)


def _nrl_draws(raw, batch):
    return [[raw[f"nrl_draw_{4 * b + j}_randint"] for j in range(4)] for b in range(batch)]


def test_normal_ranking_loss_replay_matches_fixture(raw, fx):
    args = (fx["pseudo_depth"], fx["tgt_img"], fx["tgt_normal"], fx["pseudo_normal"], _nrl_draws(raw, 2))
    value32 = L.normal_ranking_loss_replay(*args)
    assert abs(float(value32) / float(raw["nrl_loss"]) - 1) < 1e-5
    with jax.enable_x64(True):  # the original computes this loss in double
        value64 = L.normal_ranking_loss_replay(*args)
        assert value64.dtype == jnp.float64
        assert abs(float(value64) / float(raw["nrl_loss"]) - 1) < 1e-12


def test_normal_ranking_replay_rejects_draws_that_do_not_fit(raw, fx):
    draws = _nrl_draws(raw, 2)
    draws[1][0] = draws[1][0][:-1]
    with pytest.raises(ValueError, match=r"draws\[1\] pass 0"):
        L.normal_ranking_loss_replay(fx["pseudo_depth"], fx["tgt_img"], fx["tgt_normal"], fx["pseudo_normal"], draws)


def _mrl_draws(raw):
    return [raw["mrl_draw_0_randint"], raw["mrl_draw_1_randint"], raw["mrl_draw_2_rand"], raw["mrl_draw_3_randperm"]]


def test_mask_ranking_loss_replay_matches_fixture(raw, fx):
    unreliable = L.unreliable_mask(fx["pg_dynamic_mask"])
    np.testing.assert_array_equal(np.asarray(unreliable), np.asarray(fx["mrl_unreliable_mask"]))
    value = L.mask_ranking_loss_replay(fx["tgt_depth"], fx["pseudo_depth"], fx["pg_dynamic_mask"], _mrl_draws(raw))
    assert abs(float(value) / float(raw["mrl_loss"]) - 1) < 1e-5


def test_keyed_ranking_losses_are_reproducible_and_match_the_original_distribution(raw, fx, jitted):
    nrl_args = (fx["pseudo_depth"], fx["tgt_img"], fx["tgt_normal"], fx["pseudo_normal"])
    mrl_args = (fx["tgt_depth"], fx["pseudo_depth"], fx["pg_dynamic_mask"])
    keys = [jax.random.key(i) for i in range(2)]
    nrl = [float(jitted["nrl"](*nrl_args, k)) for k in keys]
    mrl = [float(jitted["mrl"](*mrl_args, k)) for k in keys]
    assert float(jitted["nrl"](*nrl_args, keys[0])) == nrl[0]
    assert float(jitted["mrl"](*mrl_args, keys[0])) == mrl[0]
    assert len(set(nrl)) == 2 and len(set(mrl)) == 2  # the key drives the sampling
    # The fixture is one draw of the original's sampling; the keyed losses sample the same way
    # (per-key spread measured ~1.3% for nrl, ~0.7% for mrl, so 5% is > 3 sigma).
    assert np.mean(nrl) == pytest.approx(float(raw["nrl_loss"]), rel=0.05)
    assert np.mean(mrl) == pytest.approx(float(raw["mrl_loss"]), rel=0.05)
    capped = float(jitted["nrl"](*nrl_args, keys[0], max_anchors=512))
    assert capped == pytest.approx(float(raw["nrl_loss"]), rel=0.15)
    assert np.isfinite(capped)


# --------------------------------------------------------------------------------- known values


def _scene(b=1, h=8, w=10, seed=0):
    rng = np.random.default_rng(seed)
    img = jnp.asarray(rng.uniform(0.05, 1.0, (b, h, w, 3)), jnp.float32)
    depth = jnp.asarray(rng.uniform(1.0, 4.0, (b, h, w, 1)), jnp.float32)
    K = jnp.asarray(np.tile([[10.0, 0, (w - 1) / 2], [0, 10.0, (h - 1) / 2], [0, 0, 1]], (b, 1, 1)), jnp.float32)
    return img, depth, K


def test_ssim_of_identical_images_is_zero_and_range():
    img, _, _ = _scene(h=12, w=14)
    ssim = jax.jit(L.ssim)
    assert float(jnp.max(jnp.abs(ssim(img, img)))) < 1e-6
    other = jnp.flip(img, axis=2)
    out = ssim(img, other)
    assert float(jnp.min(out)) >= 0.0 and float(jnp.max(out)) <= 1.0 and float(jnp.mean(out)) > 0.05
    np.testing.assert_allclose(np.asarray(out), np.asarray(ssim(other, img)), atol=1e-6)


def test_semantic_loss_known_values():
    sem = jax.jit(L.semantic_loss)
    rng = np.random.default_rng(0)
    shapes = [(2, 16 // 2**i, 20 // 2**i, c) for i, c in enumerate([4, 6, 8, 8, 3])]  # sizes differ per level
    feats = [jnp.asarray(rng.normal(size=shape), jnp.float32) for shape in shapes]
    assert abs(float(sem(feats, feats))) < 1e-6
    assert float(sem(feats, [-f for f in feats])) == pytest.approx(2.0, abs=1e-6)
    assert abs(float(sem(feats, [3.0 * f for f in feats]))) < 1e-6  # cosine ignores scale
    # One level orthogonal (cos 0), others identical: 1 − 4/5.
    ortho = [f for f in feats]
    ortho[4] = jnp.concatenate([feats[4][..., 1:2], -feats[4][..., 0:1], jnp.zeros_like(feats[4][..., 2:])], -1)
    base = [f.at[..., 2:].set(0.0) if i == 4 else f for i, f in enumerate(feats)]
    assert float(sem(base, ortho)) == pytest.approx(0.2, abs=1e-6)


_boundary = jax.jit(L.boundary_loss)


@pytest.mark.parametrize("scale", [0.01, 1.0, 37.0])
def test_boundary_loss_is_zero_for_scaled_depth(scale):
    _, depth, K = _scene(b=2, h=12, w=14)
    assert abs(float(_boundary(depth, scale * depth, K))) < 1e-6


def test_boundary_loss_is_invariant_to_pseudo_scale_and_masks_invalid_pixels():
    _, depth, K = _scene(b=2, h=12, w=14, seed=1)
    _, pseudo, _ = _scene(b=2, h=12, w=14, seed=2)
    base = float(_boundary(depth, pseudo, K))
    assert base > 1e-3
    assert float(_boundary(depth, 5.0 * pseudo, K)) == pytest.approx(base, rel=1e-5)
    # A hole of zeros (invalid pixels) in a pseudo depth proportional to depth: still zero.
    holed = (2.0 * depth).at[:, 3:6, 4:8].set(0.0)
    assert abs(float(_boundary(depth, holed, K))) < 1e-6
    normal_term, edge_term = L.boundary_terms(depth, pseudo, K)
    assert base == pytest.approx(0.1 * float(normal_term) + 0.1 * float(edge_term), rel=1e-6)


def test_masked_lower_median():
    x = jnp.array([4.0, 1.0, 3.0, 2.0, 100.0]).reshape(1, 1, 5, 1)
    mask = jnp.array([True, True, True, True, False]).reshape(1, 1, 5, 1)
    assert float(L.masked_lower_median(x, mask)[0, 0, 0, 0]) == 2.0  # lower median of 1, 2, 3, 4
    assert float(L.masked_lower_median(x, jnp.zeros_like(mask))[0, 0, 0, 0]) == 1.0  # empty → 1


def test_masked_lower_median_matches_sorting():
    """The sort-free search against numpy's sort: negative values, ties, +-0, extremes, one valid pixel."""
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 3.0, (6, 9, 11, 1)).astype(np.float32)
    x[1] = np.round(x[1])  # many ties
    x[2, :3] = 0.0
    x[2, 3:5] = -0.0
    x[3, 0, :4, 0] = [np.finfo(np.float32).max, -np.finfo(np.float32).max, 1e-45, -1e-45]
    mask = rng.uniform(size=x.shape) < 0.7
    mask[4] = False
    mask[4, 5, 6] = True  # one valid pixel
    mask[5] = True
    got = np.asarray(jax.jit(L.masked_lower_median)(jnp.asarray(x), jnp.asarray(mask)))[:, 0, 0, 0]
    for i in range(6):
        vals = np.sort(x[i][mask[i]])
        assert got[i] == vals[(len(vals) - 1) // 2], i
    # The gradient is one-hot at the pixel that holds the median (distinct values here).
    xd = jnp.asarray(rng.permutation(x[0].size).reshape(1, 9, 11, 1).astype(np.float32))
    grad = np.asarray(jax.grad(lambda v: L.masked_lower_median(v, jnp.asarray(mask[:1]))[0, 0, 0, 0])(xd))
    med = float(L.masked_lower_median(xd, jnp.asarray(mask[:1]))[0, 0, 0, 0])
    np.testing.assert_array_equal(grad, (np.asarray(xd) == med).astype(np.float32))


def test_mean_on_mask_rule():
    values = jnp.arange(200.0)
    assert float(L.mean_on_mask(values, values < 100)) == 0.0  # 100 pixels is not more than 100
    assert float(L.mean_on_mask(values, values < 102)) == pytest.approx(50.5)
    assert float(L.mean_on_mask(values, values < 3, min_pixels=0)) == pytest.approx(1.0)


def test_dynamic_mask_counts_invalid_pixels_as_reliable():
    img, depth, K = _scene(b=1, h=12, w=14)
    zero = jnp.zeros((1, 6))
    pg = jax.jit(lambda *a: L.photo_and_geometry_loss(*a, min_pixels=0))
    _, _, dynamic = pg(img, [img], depth, [depth * 1.5], [zero], [zero], K)
    # Identity warp of the same image: the auto-mask drops every pixel (no improvement over the
    # identity), so diff_depth counts as 0 and the weight is 1 everywhere.
    np.testing.assert_allclose(np.asarray(dynamic), 1.0)


def test_invalid_pseudo_depth_pixels_do_not_count_in_ranking_and_normal_terms():
    img, depth, K = _scene(b=1, h=16, w=20, seed=4)
    invalid = jnp.zeros_like(depth, bool).at[:, 4:9, 6:12].set(True)
    pseudo = jnp.where(invalid, 0.0, depth * 1.3)
    dynamic = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.0, depth.shape), jnp.float32)
    key = jax.random.key(3)
    pseudo_normal = L.depth_to_normals(pseudo, K)
    rim = ~L.boundary_valid_mask(pseudo)  # the hole and the pixels whose normals it corrupts

    @jax.jit
    def terms(d, normal):
        return (
            L.mask_ranking_loss(d, pseudo, dynamic, key),
            L.normal_ranking_loss(pseudo, img, normal, pseudo_normal, key),
            L.normal_l1_loss(normal, pseudo_normal, ~rim),
        )

    normal = L.depth_to_normals(depth, K)
    base = terms(depth, normal)
    # Changing the prediction where the label is invalid changes nothing (the normal L1 ignores
    # the rim too, since normals there depend on invalid neighbours).
    flipped = jnp.broadcast_to(jnp.array([0.6, 0.0, 0.8]), normal.shape)  # not a rotation of them all
    changed = terms(jnp.where(invalid, depth * 3.0 + 1.0, depth), jnp.where(rim, flipped, normal))
    for a, b in zip(base, changed):
        assert np.isfinite(float(a)) and float(a) > 0
        assert float(a) == pytest.approx(float(b), rel=1e-6)
    # ... while the same change on valid pixels does change them.
    moved = terms(jnp.where(invalid, depth, depth * 3.0 + 1.0), jnp.where(rim, normal, flipped))
    assert all(abs(float(a) - float(b)) > 1e-4 for a, b in zip(base, moved))


# ------------------------------------------------------------------------------------ gradients


def _tiny64(b=1, h=8, w=10, seed=3):
    rng = np.random.default_rng(seed)
    img = jnp.asarray(rng.uniform(0.05, 1.0, (b, h, w, 3)))
    ref = jnp.asarray(np.clip(np.asarray(img) + rng.normal(0, 0.1, (b, h, w, 3)), 0.01, 1.0))
    depth = jnp.asarray(rng.uniform(1.0, 3.0, (b, h, w, 1)))
    ref_depth = jnp.asarray(rng.uniform(1.0, 3.0, (b, h, w, 1)))
    pose = jnp.asarray(rng.normal(0, 0.02, (b, 6)))
    K = jnp.asarray(np.tile([[8.0, 0, (w - 1) / 2], [0, 8.0, (h - 1) / 2], [0, 0, 1]], (b, 1, 1)))
    pseudo = depth * jnp.asarray(1 + 0.2 * rng.uniform(-1, 1, (b, h, w, 1)))
    return img, ref, depth, ref_depth, pose, K, pseudo


def _check(f, args):
    check_grads(jax.jit(f), args, order=1, modes=("rev",), eps=1e-6, atol=1e-5, rtol=1e-5)


def test_gradients_photometric_float64():
    # One check over the sum of the photometric losses keeps the number of compilations low.
    # The dynamic weight (1 − diff_depth) is a constant for the gradient (stop_gradient, as the
    # lineage's .detach()), so finite differences only agree with it switched off; the test below
    # checks the stop-gradient itself.
    with jax.enable_x64(True):
        img, ref, depth, ref_depth, pose, K, _ = _tiny64()

        def f(x, d, rd, p):
            photo, geometry, _ = L.photo_and_geometry_loss(
                x, [ref], d, [rd], [p], [-p], K, min_pixels=0, dynamic_weight=False
            )
            consistency = L.geometry_consistency_loss(d, rd, jnp.ones_like(d), min_pixels=0)
            return jnp.mean(L.ssim(x, ref) ** 2) + photo + geometry + consistency

        _check(f, (img, depth, ref_depth, pose))


def test_dynamic_weight_is_a_constant_for_the_gradient():
    img, ref, depth, ref_depth, pose, K, _ = (jnp.asarray(a, jnp.float32) for a in _tiny64())
    weight = 1 - L.pairwise_loss(img, ref, depth, ref_depth, pose, K, use_ssim=False)[2]

    def photo_map(d, dynamic_weight):
        return L.pairwise_loss(img, ref, d, ref_depth, pose, K, use_ssim=False, dynamic_weight=dynamic_weight)[0]

    g_weighted = jax.grad(lambda d: jnp.sum(photo_map(d, True)))
    g_fixed = jax.grad(lambda d: jnp.sum(photo_map(d, False) * weight))
    both_grads = jax.jit(lambda d: (g_weighted(d), g_fixed(d)))
    a, b = (np.asarray(g) for g in both_grads(depth))
    assert np.abs(b).max() > 0
    np.testing.assert_allclose(a, b, atol=1e-5 * np.abs(b).max())


def test_gradients_other_losses_float64():
    with jax.enable_x64(True):
        img, _, depth, _, _, K, pseudo = _tiny64(h=14, w=16)
        key = jax.random.key(0)
        pseudo_normal = L.depth_to_normals(pseudo, K)
        dynamic = jnp.asarray(np.random.default_rng(1).uniform(0.5, 1.0, depth.shape))
        rng = np.random.default_rng(0)
        teacher = [jnp.asarray(rng.normal(size=(1, 4, 5, 6))), jnp.asarray(rng.normal(size=(1, 2, 3, 4)))]
        feats = [t + jnp.asarray(rng.normal(size=t.shape)) for t in teacher]

        def f(d, a, b):
            normal = L.depth_to_normals(d, K)
            return (
                L.boundary_loss(d, pseudo, K)
                + L.smooth_loss(d, img)
                + L.normal_l1_loss(normal, pseudo_normal)
                + L.semantic_loss([a, b], teacher)
                + L.normal_ranking_loss(pseudo, img, normal, pseudo_normal, key)
                + L.mask_ranking_loss(d, pseudo, dynamic, key)
            )

        _check(f, (depth, *feats))


def _total_inputs(b=1, h=12, w=14, depth_value=None, seed=0):
    rng = np.random.default_rng(seed)
    img = jnp.asarray(rng.uniform(0.05, 1.0, (b, h, w, 3)), jnp.float32)
    refs = [
        jnp.asarray(np.clip(np.asarray(img) + rng.normal(0, 0.05, img.shape), 0.0, 1.0), jnp.float32)
        for _ in range(2)
    ]
    if depth_value is None:
        depth = jnp.asarray(rng.uniform(1.0, 3.0, (b, h, w, 1)), jnp.float32)
    else:
        depth = jnp.full((b, h, w, 1), depth_value, jnp.float32)
    ref_depths = [depth * 1.01, depth * 0.99]
    poses = [jnp.asarray(rng.normal(0, 0.01, (b, 6)), jnp.float32) for _ in range(2)]
    poses_inv = [-p for p in poses]
    K = jnp.asarray(np.tile([[10.0, 0, (w - 1) / 2], [0, 10.0, (h - 1) / 2], [0, 0, 1]], (b, 1, 1)), jnp.float32)
    pseudo = jnp.asarray(rng.uniform(0.5, 2.0, (b, h, w, 1)), jnp.float32)
    feats = [jnp.asarray(rng.normal(size=(b, h // 2, w // 2, 4)), jnp.float32)]
    teacher = [jnp.asarray(rng.normal(size=(b, h // 2, w // 2, 4)), jnp.float32)]
    return img, refs, depth, ref_depths, poses, poses_inv, K, pseudo, feats, teacher


ALL_ON = L.LossWeights(smooth=0.1, normal_l1=0.1, mask_rank=0.1, normal_rank=0.1, min_valid_pixels=0)


def _total_value_and_grad(weights):
    def f(depth, ref_depths, poses, feats, img, refs, poses_inv, K, pseudo, teacher, key):
        return L.total_loss(
            img, refs, depth, ref_depths, poses, poses_inv, K,
            pseudo_depth=pseudo, feats=feats, teacher_feats=teacher, weights=weights, rng=key,
        )  # fmt: skip

    return jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2, 3), has_aux=True))


# The jitted total loss is compiled once per xdist worker: its tests stay on one worker
# (pyproject's --dist loadgroup), else a second worker compiles it again.
TOTAL_GROUP = group("losses_total")


@pytest.fixture(scope="module")
def total_fn():
    return _total_value_and_grad(ALL_ON)


def _call_total(fn, inputs, key=0):
    img, refs, depth, ref_depths, poses, poses_inv, K, pseudo, feats, teacher = inputs
    return fn(depth, ref_depths, poses, feats, img, refs, poses_inv, K, pseudo, teacher, jax.random.key(key))


def _all_finite(tree):
    return all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(tree))


@TOTAL_GROUP
def test_total_loss_terms_and_gradients(total_fn):
    (loss, aux), grads = _call_total(total_fn, _total_inputs())
    assert set(aux) == set(L.AUX_KEYS)
    w = ALL_ON
    expected = (
        w.photo * aux["photo"] + w.geometry * aux["geometry"] + w.boundary * aux["boundary"]
        + w.semantic * aux["semantic"] + w.smooth * aux["smooth"] + w.normal_l1 * aux["normal_l1"]
        + w.mask_rank * aux["mask_rank"] + w.normal_rank * aux["normal_rank"]
    )  # fmt: skip
    assert float(loss) == pytest.approx(float(expected), rel=1e-6)
    assert float(aux["total"]) == float(loss)
    for k in ("photo", "geometry", "boundary", "semantic", "smooth", "normal_l1", "mask_rank", "normal_rank"):
        assert float(aux[k]) > 0, k
    assert _all_finite(grads) and float(jnp.max(jnp.abs(grads[0]))) > 0


def test_stage_one_has_no_semantic_term():
    img, refs, depth, ref_depths, poses, poses_inv, K, pseudo, feats, teacher = _total_inputs()
    w = L.LossWeights(min_valid_pixels=0)
    total = jax.jit(L.total_loss, static_argnames=("weights",))
    stage1, aux1 = total(img, refs, depth, ref_depths, poses, poses_inv, K, pseudo_depth=pseudo, weights=w)
    stage2, aux2 = total(
        img, refs, depth, ref_depths, poses, poses_inv, K, pseudo_depth=pseudo, feats=feats,
        teacher_feats=teacher, weights=w,
    )  # fmt: skip
    assert float(aux1["semantic"]) == 0.0 and float(aux2["semantic"]) > 0
    assert float(stage2) == pytest.approx(float(stage1) + 0.01 * float(aux2["semantic"]), rel=1e-6)
    expected1 = aux1["photo"] + aux1["geometry"] + aux1["boundary"]  # α = β = γ = 1
    assert float(stage1) == pytest.approx(float(expected1), rel=1e-6)
    assert float(aux1["boundary"]) == pytest.approx(
        0.1 * float(aux1["boundary_normal"]) + 0.1 * float(aux1["boundary_edge"]), rel=1e-6
    )


def test_loss_weights_from_mapping_and_input_errors():
    w = L.LossWeights.from_mapping({"photo": 2.0, "semantic": 0.0})
    assert w.photo == 2.0 and w.semantic == 0.0 and w.theta == 0.1
    with pytest.raises(ValueError, match="photo_weight"):
        L.LossWeights.from_mapping({"photo_weight": 1.0})
    img, refs, depth, ref_depths, poses, poses_inv, K, pseudo, feats, teacher = _total_inputs()
    with pytest.raises(ValueError, match="pseudo_depth"):
        L.total_loss(img, refs, depth, ref_depths, poses, poses_inv, K, weights=L.LossWeights())
    with pytest.raises(ValueError, match="rng"):
        L.total_loss(img, refs, depth, ref_depths, poses, poses_inv, K, pseudo_depth=pseudo, weights=ALL_ON)
    with pytest.raises(ValueError, match="teacher_feats"):
        L.total_loss(img, refs, depth, ref_depths, poses, poses_inv, K, pseudo_depth=pseudo, feats=feats,
                     weights=L.LossWeights())  # fmt: skip
    with pytest.raises(ValueError, match="one entry per reference"):
        L.total_loss(img, refs, depth, ref_depths[:1], poses, poses_inv, K, pseudo_depth=pseudo,
                     weights=L.LossWeights())  # fmt: skip


# ------------------------------------------------------------------------------------ NaN safety


@TOTAL_GROUP
@pytest.mark.parametrize("depth_value", [1 / 10.01, 100.0, "mixed"])
def test_no_nan_at_network_depth_extremes(total_fn, depth_value):
    inputs = list(_total_inputs(depth_value=None if depth_value == "mixed" else depth_value))
    if depth_value == "mixed":  # a random mix of both extremes: the sharpest edges possible
        pick = np.random.default_rng(0).uniform(size=inputs[2].shape) < 0.5
        inputs[2] = jnp.asarray(np.where(pick, 1 / 10.01, 100.0), jnp.float32)
        inputs[3] = [inputs[2][:, ::-1], inputs[2][:, :, ::-1]]
    (loss, aux), grads = _call_total(total_fn, inputs)
    assert _all_finite((loss, aux)) and _all_finite(grads)


@TOTAL_GROUP
def test_no_nan_for_empty_mask_and_constant_pseudo_depth(total_fn):
    img, refs, depth, ref_depths, poses, poses_inv, K, pseudo, feats, teacher = _total_inputs()
    black = jnp.zeros_like(img)  # no pixel passes the colour-validity test: empty mask
    inputs = (black, [jnp.zeros_like(r) for r in refs], depth, ref_depths, poses, poses_inv, K,
              jnp.full_like(pseudo, 3.0), feats, teacher)  # fmt: skip
    (loss, aux), grads = _call_total(total_fn, inputs)
    assert float(aux["photo"]) == 0.0 and float(aux["geometry"]) == 0.0
    assert _all_finite((loss, aux)) and _all_finite(grads)
    # Constant pseudo depth (and constant predicted depth: zero gradients everywhere).
    inputs = (img, refs, jnp.full_like(depth, 2.0), ref_depths, poses, poses_inv, K, jnp.full_like(pseudo, 3.0),
              feats, teacher)  # fmt: skip
    (loss, aux), grads = _call_total(total_fn, inputs)
    assert _all_finite((loss, aux)) and _all_finite(grads)
    # Pseudo depth entirely invalid (all zeros): every pseudo-label term is masked out.
    inputs = (img, refs, depth, ref_depths, poses, poses_inv, K, jnp.zeros_like(pseudo), feats, teacher)
    (loss, aux), grads = _call_total(total_fn, inputs)
    assert float(aux["boundary"]) == 0.0
    assert _all_finite((loss, aux)) and _all_finite(grads)


# ---------------------------------------------------------------------------------- shape errors


def both(a, b):
    """Regex matching a message that names both shapes, in either order."""
    return f"(?s)(?=.*{re.escape(str(a))})(?=.*{re.escape(str(b))})"


def test_shape_mismatches_raise_value_errors_naming_both_shapes():
    img, depth, K = _scene(h=8, w=10)
    small = jnp.ones((1, 8, 9, 3))
    small_depth = jnp.ones((1, 8, 9, 1))
    with pytest.raises(ValueError, match=both((1, 8, 10, 3), (1, 8, 9, 3))):
        L.ssim(img, small)
    with pytest.raises(ValueError, match=both((1, 8, 10, 3), (1, 8, 9, 3))):
        L.pairwise_loss(img, small, depth, depth, jnp.zeros((1, 6)), K)
    with pytest.raises(ValueError, match=both((1, 8, 10, 3), (1, 8, 9, 3))):
        L.photo_and_geometry_loss(img, [small], depth, [depth], [jnp.zeros((1, 6))], [jnp.zeros((1, 6))], K)
    with pytest.raises(ValueError, match=both((1, 8, 10, 1), (1, 8, 9, 1))):
        L.boundary_loss(depth, small_depth, K)
    with pytest.raises(ValueError, match=both((1, 4, 5, 8), (1, 4, 5, 6))):
        L.semantic_loss([jnp.ones((1, 4, 5, 8))], [jnp.ones((1, 4, 5, 6))])
    with pytest.raises(ValueError, match="levels"):
        L.semantic_loss([jnp.ones((1, 4, 5, 8))] * 2, [jnp.ones((1, 4, 5, 8))])
    with pytest.raises(ValueError, match=both((1, 8, 10, 3), (1, 8, 9, 3))):
        L.normal_l1_loss(jnp.ones((1, 8, 10, 3)), small)
    with pytest.raises(ValueError, match=both((1, 8, 10, 1), (1, 8, 9, 1))):
        L.smooth_loss(small_depth, img)
    with pytest.raises(ValueError, match=both((1, 8, 10, 1), (1, 8, 9, 1))):
        L.mask_ranking_loss(depth, small_depth, depth, jax.random.key(0))
    with pytest.raises(ValueError, match=both((1, 8, 10, 3), (1, 8, 9, 3))):
        L.normal_ranking_loss(depth, img, img, small, jax.random.key(0))


# ----------------------------------------------------------------------------------- compilation


@TOTAL_GROUP
def test_second_call_with_new_values_does_not_recompile(total_fn):
    _call_total(total_fn, _total_inputs(seed=1))  # compiled already by earlier tests or here
    size = total_fn._cache_size()
    _call_total(total_fn, _total_inputs(seed=2), key=5)
    assert total_fn._cache_size() == size == 1
