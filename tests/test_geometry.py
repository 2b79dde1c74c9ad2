"""borejax.geometry: parity with SC-Depth's inverse warp, hand-computed warps, gradients, errors.

Fixture tolerances. The warp samples images at projected coordinates of order 300 px, where one
float32 ulp is ~3e-5 px; samples whose bilinear footprint straddles the zero padding turn that
into value errors of ~|image step|·3e-5. The fixture itself, recomputed in float64 from its own
inputs, is off by up to 5.7e-5 (image, max 1) and 5.5e-4 (depth, max ~10), and by 4.8e-6 / 3.2e-6
of the maximum at the 99th percentile. The bounds used here are 3-4x those: a max error of 2e-4 of
the largest value and a 99th-percentile error of 2e-5 of it (measured: 8.1e-5 and 6.7e-6).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from borejax import geometry


def nhwc(a):
    return jnp.asarray(np.transpose(a, (0, 2, 3, 1)))


@pytest.fixture(scope="module")
def fx(golden):
    d = golden("losses_sc_depth.npz")
    return {
        "K": jnp.asarray(d["intrinsics"]),
        "ref_img": nhwc(d["ref_img_0"]),
        "tgt_depth": nhwc(d["tgt_depth"]),
        "ref_depth": nhwc(d["ref_depth_0"]),
        "pose": jnp.asarray(d["pose_0"]),
        "pose_mat": d["warp_pose_mat"],
        "points": np.transpose(d["warp_points3d"], (0, 2, 3, 1)),
        "projected_img": np.transpose(d["warp_projected_img"], (0, 2, 3, 1)),
        "projected_depth": np.transpose(d["warp_projected_depth"], (0, 2, 3, 1)),
        "computed_depth": np.transpose(d["warp_computed_depth"], (0, 2, 3, 1)),
    }


@pytest.fixture(scope="module")
def warp_jit():
    return jax.jit(geometry.inverse_warp, static_argnames=("sampling",))


def max_rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.abs(a - b).max() / np.abs(b).max()


def assert_close_to_fixture(ours, ref, max_tol=2e-4, bulk_tol=2e-5):
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    err = np.abs(ours - ref)
    scale = np.abs(ref).max()
    assert err.max() <= max_tol * scale, f"max error {err.max():.3g} > {max_tol} x {scale:.3g}"
    assert np.quantile(err, 0.99) <= bulk_tol * scale, f"99th-percentile error {np.quantile(err, 0.99):.3g}"


def test_pose_vec2mat_matches_fixture(fx):
    np.testing.assert_allclose(np.asarray(geometry.pose_vec2mat(fx["pose"])), fx["pose_mat"], atol=1e-7)


def test_euler_order_is_rx_ry_rz():
    a, b, c = 0.3, -0.2, 0.5
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    pose = jnp.array([[1.0, 2.0, 3.0, a, b, c]])
    mat = np.asarray(geometry.pose_vec2mat(pose))[0]
    np.testing.assert_allclose(mat[:, :3], rx @ ry @ rz, atol=1e-6)
    np.testing.assert_allclose(mat[:, 3], [1.0, 2.0, 3.0])
    # A different order gives a different matrix, so the check above can fail.
    assert np.abs(mat[:, :3] - rz @ ry @ rx).max() > 1e-2


def test_backproject_matches_fixture(fx):
    pts = geometry.backproject(fx["tgt_depth"], fx["K"])
    assert max_rel(pts, fx["points"]) < 1e-6


def test_inverse_warp_matches_fixture(fx, warp_jit):
    warped, projected, computed, valid = warp_jit(
        fx["ref_img"], fx["tgt_depth"], fx["ref_depth"], fx["pose"], fx["K"]
    )
    assert warped.shape == fx["projected_img"].shape and valid.shape == computed.shape
    assert_close_to_fixture(warped, fx["projected_img"])
    assert_close_to_fixture(projected, fx["projected_depth"])
    assert max_rel(computed, fx["computed_depth"]) < 1e-6
    # The lineage's convention puts about 2% of the samples outside the image (golden README).
    outside = 1 - float(jnp.mean(valid))
    assert 0.005 < outside < 0.05
    # Samples outside read exactly 0.
    assert float(jnp.max(jnp.abs(warped) * (1 - valid) * (projected == 0))) == 0.0


def _tiny_scene(b=1, h=8, w=10, seed=0, depth=2.0):
    rng = np.random.default_rng(seed)
    img = jnp.asarray(rng.uniform(0.1, 1.0, (b, h, w, 3)), jnp.float32)
    d = jnp.full((b, h, w, 1), depth, jnp.float32)
    K = jnp.asarray(np.tile([[8.0, 0, (w - 1) / 2], [0, 8.0, (h - 1) / 2], [0, 0, 1]], (b, 1, 1)), jnp.float32)
    return img, d, K


def test_identity_pose_warps_image_onto_itself_exact_sampling(warp_jit):
    img, depth, K = _tiny_scene()
    warped, projected, computed, valid = warp_jit(
        img, depth, depth, jnp.zeros((1, 6)), K, sampling="exact"
    )
    np.testing.assert_allclose(np.asarray(warped), np.asarray(img), atol=1e-6)
    np.testing.assert_allclose(np.asarray(projected), 2.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(computed), 2.0, atol=1e-6)
    assert float(jnp.min(valid)) == 1.0


def test_identity_pose_lineage_sampling_is_the_documented_stretch(warp_jit):
    # For an image linear in (u, v), bilinear sampling is exact, so the identity warp under the
    # lineage convention must equal I(u·W/(W−1) − ½, v·H/(H−1) − ½) wherever that lies inside.
    h, w = 8, 10
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    plane = lambda uu, vv: 0.1 + 0.05 * uu + 0.03 * vv  # noqa: E731
    img = jnp.asarray(np.repeat(plane(u, v)[None, ..., None], 3, axis=-1), jnp.float32)
    _, depth, K = _tiny_scene(h=h, w=w)
    warped, _, _, valid = warp_jit(img, depth, depth, jnp.zeros((1, 6)), K)
    su, sv = u * w / (w - 1) - 0.5, v * h / (h - 1) - 0.5
    inside = (su >= 0) & (su <= w - 1) & (sv >= 0) & (sv <= h - 1)
    np.testing.assert_array_equal(np.asarray(valid)[0, ..., 0], inside.astype(np.float32))
    np.testing.assert_allclose(np.asarray(warped)[0, ..., 0][inside], plane(su, sv)[inside], atol=1e-5)
    # ... and differs from the image itself, so this is not the exact convention.
    assert np.abs(np.asarray(warped)[0, ..., 0][inside] - plane(u, v)[inside]).max() > 0.01


def test_one_pixel_translation(warp_jit):
    img, depth, K = _tiny_scene()
    tx = float(depth[0, 0, 0, 0] / K[0, 0, 0])  # moves every point by exactly one column
    pose = jnp.array([[tx, 0, 0, 0, 0, 0]], jnp.float32)
    warped, _, _, valid = warp_jit(img, depth, depth, pose, K, sampling="exact")
    np.testing.assert_allclose(np.asarray(warped)[:, :, :-1], np.asarray(img)[:, :, 1:], atol=1e-5)
    assert float(jnp.max(jnp.abs(warped[:, :, -1]))) < 1e-5  # sampled beyond the right edge
    assert float(jnp.max(valid[:, :, -1])) == 0.0 and float(jnp.min(valid[:, :, :-1])) == 1.0


def test_bilinear_sample_values_and_zero_padding():
    img = jnp.arange(12.0).reshape(1, 3, 4, 1)  # rows [0..3], [4..7], [8..11]
    coords = jnp.array([[[[0.5, 0.0], [1.0, 1.5], [-0.5, 0.0], [3.0, 2.0], [10.0, 1.0]]]])
    out, inside = geometry.bilinear_sample(img, coords)
    # (0.5, 0) → mean of 0 and 1; (1, 1.5) → mean of 5 and 9; (−0.5, 0) → half of pixel 0 (the
    # other tap is padding); (3, 2) → last pixel; far outside → 0.
    np.testing.assert_allclose(np.asarray(out)[0, 0, :, 0], [0.5, 7.0, 0.0, 11.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(inside)[0, 0, :, 0], [1, 1, 0, 1, 0])
    out2, _ = geometry.bilinear_sample(img + 2.0, jnp.array([[[[-0.5, 0.0]]]]))
    np.testing.assert_allclose(float(out2[0, 0, 0, 0]), 1.0, atol=1e-6)  # 0.5 · (0 + 2)


def test_inverse_warp_gradients_float64():
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        b, h, w = 1, 8, 10
        ref = jnp.asarray(rng.uniform(0, 1, (b, h, w, 3)))
        ref_depth = jnp.asarray(rng.uniform(1, 3, (b, h, w, 1)))
        K = jnp.asarray([[[8.0, 0, 4.5], [0, 8.0, 3.5], [0, 0, 1]]])
        weights = jnp.asarray(rng.normal(size=(b, h, w, 5)))

        def f(depth, pose):
            warped, projected, computed, _ = geometry.inverse_warp(ref, depth, ref_depth, pose, K)
            return jnp.sum(jnp.concatenate([warped, projected, computed], -1) * weights)

        depth = jnp.asarray(rng.uniform(1, 3, (b, h, w, 1)))
        pose = jnp.asarray(rng.normal(0, 0.02, (b, 6)))
        check_grads(jax.jit(f), (depth, pose), order=1, modes=("rev",), eps=1e-6, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("depth_value", [1 / 10.01, 100.0])
def test_no_nan_at_depth_extremes(depth_value):
    img, _, K = _tiny_scene(b=2)
    depth = jnp.full((2, 8, 10, 1), depth_value, jnp.float32)
    # Large motions too, so that points land behind the camera and far outside.
    pose = jnp.array([[0.5, -0.3, -2.0, 0.3, -0.4, 0.2], [0.0, 0.0, 150.0, 0.0, 0.0, 0.0]], jnp.float32)

    def f(depth, pose):
        warped, projected, computed, valid = geometry.inverse_warp(img, depth, depth, pose, K)
        return jnp.sum(warped) + jnp.sum(projected) + jnp.sum(computed) + jnp.sum(valid)

    value, grads = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(depth, pose)
    assert np.isfinite(float(value))
    assert all(np.isfinite(np.asarray(g)).all() for g in grads)


def test_shape_mismatches_name_both_shapes():
    img, depth, K = _tiny_scene()
    bad_depth = jnp.ones((1, 8, 9, 1))
    with pytest.raises(ValueError, match=r"\(1, 8, 9, 1\).*\(1, 8, 10, 1\)"):
        geometry.inverse_warp(img, depth, bad_depth, jnp.zeros((1, 6)), K)
    with pytest.raises(ValueError, match=r"\(1, 8, 9, 1\).*\(1, 8, 10, 1\)"):
        geometry.inverse_warp(img, bad_depth, bad_depth, jnp.zeros((1, 6)), K)
    with pytest.raises(ValueError, match=r"pose.*\(1, 6\).*\(1, 7\)"):
        geometry.inverse_warp(img, depth, depth, jnp.zeros((1, 7)), K)
    with pytest.raises(ValueError, match="sampling"):
        geometry.inverse_warp(img, depth, depth, jnp.zeros((1, 6)), K, sampling="nearest")


def test_second_call_does_not_recompile():
    # A wrapper of its own: jit caches are shared by every jit of the same Python function.
    f = jax.jit(lambda *args: geometry.inverse_warp(*args))
    img, depth, K = _tiny_scene()
    f(img, depth, depth, jnp.zeros((1, 6)), K)
    assert f._cache_size() == 1
    f(img * 0.5, depth * 3.0, depth + 1.0, jnp.full((1, 6), 0.01, jnp.float32), K * 1.1)
    assert f._cache_size() == 1
