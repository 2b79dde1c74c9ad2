"""tests.reference.losses: the PyTorch reference losses against the SC-Depth fixture
(golden/losses_sc_depth.npz) and against borejax's values and jax.grad.

Fixture tolerances are those of tests/test_losses.py and tests/test_geometry.py for the same
quantities (warp maps: 2e-4 max / 2e-5 at the 99th percentile, relative to the largest value;
pairwise maps 5e-4 / 2e-5; SSIM and photo loss 1e-5; geometry loss 3e-5; masks equal but for
0.01% of the pixels). Against borejax, on the same float32 inputs: values to 1e-5 relative,
gradients to 1e-4 of their largest magnitude.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from borejax import losses as L
from tests.reference import losses as T


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-30)


def assert_map_close(ours, ref, max_tol, bulk_tol=2e-5):
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape
    err = np.abs(ours - ref)
    scale = np.abs(ref).max()
    assert err.max() <= max_tol * scale, f"max error {err.max():.3g}"
    assert np.quantile(err, 0.99) <= bulk_tol * scale, f"99th-percentile error {np.quantile(err, 0.99):.3g}"


def assert_mask_close(ours, ref, max_fraction=1e-4):
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape
    differ = np.mean(np.abs(ours - ref) > 1e-4)
    assert differ <= max_fraction, f"{differ:.3g} of the pixels differ"


# ------------------------------------------------------------------------------ fixture parity


@pytest.fixture(scope="module")
def raw(golden):
    return golden("losses_sc_depth.npz")


@pytest.fixture(scope="module")
def fx(raw):
    return {k: torch.from_numpy(v) for k, v in raw.items() if v.dtype.kind == "f"}


def test_ssim_matches_fixture(raw, fx):
    out = T.ssim(fx["ssim_x"], fx["ssim_y"])
    assert out.shape == fx["ssim_out"].shape
    assert rel_err(out, raw["ssim_out"]) < 1e-5


def test_pose_vec2mat_matches_fixture(raw, fx):
    np.testing.assert_allclose(T.pose_vec2mat(fx["pose_0"]).numpy(), raw["warp_pose_mat"], atol=1e-7)


def test_inverse_warp_matches_fixture(raw, fx):
    warped, projected, computed, valid = T.inverse_warp(
        fx["ref_img_0"], fx["tgt_depth"], fx["ref_depth_0"], fx["pose_0"], fx["intrinsics"]
    )
    assert_map_close(warped, raw["warp_projected_img"], 2e-4)
    assert_map_close(projected, raw["warp_projected_depth"], 2e-4)
    assert rel_err(computed, raw["warp_computed_depth"]) < 1e-6
    # About 2% of the lineage's samples fall outside the image (golden README) and read 0.
    assert valid.shape == computed.shape
    assert 0.005 < 1 - float(valid.mean()) < 0.05
    assert float((warped.abs() * (1 - valid) * (projected == 0)).max()) == 0.0


@pytest.mark.parametrize("prefix,flags", [
    ("pair_", {}),
    ("pair_noflags_", {"use_ssim": False, "auto_mask": False, "dynamic_weight": False}),
])  # fmt: skip
def test_pairwise_loss_matches_fixture(raw, fx, prefix, flags):
    out = T.pairwise_loss(
        fx["tgt_img"], fx["ref_img_0"], fx["tgt_depth"], fx["ref_depth_0"], fx["pose_0"], fx["intrinsics"], **flags
    )
    for name, ours in zip(("diff_img", "diff_color", "diff_depth"), out[:3]):
        assert_map_close(ours, raw[prefix + name], 5e-4)
    assert_mask_close(out[3], raw[prefix + "valid_mask"])


def test_photo_and_geometry_loss_matches_fixture(raw, fx):
    photo, geometry, dynamic = T.photo_and_geometry_loss(
        fx["tgt_img"], [fx["ref_img_0"], fx["ref_img_1"]], fx["tgt_depth"], [fx["ref_depth_0"], fx["ref_depth_1"]],
        [fx["pose_0"], fx["pose_1"]], [fx["pose_inv_0"], fx["pose_inv_1"]], fx["intrinsics"],
    )  # fmt: skip
    assert abs(float(photo) / float(raw["pg_photo_loss"]) - 1) < 1e-5
    assert abs(float(geometry) / float(raw["pg_geometry_loss"]) - 1) < 3e-5
    assert_mask_close(dynamic, raw["pg_dynamic_mask"])
    assert np.quantile(np.abs(dynamic.numpy() - raw["pg_dynamic_mask"]), 0.999) < 1e-5
    assert not dynamic.requires_grad


# ------------------------------------------------------------------------------ borejax parity


def _smooth(rng, shape, coarse, lo, hi):
    """Random field in [lo, hi]: a coarse uniform grid, bilinearly upsampled to shape (B, C, H, W)."""
    grid = torch.from_numpy(rng.uniform(lo, hi, (*shape[:2], *coarse)).astype(np.float32))
    return F.interpolate(grid, size=shape[2:], mode="bilinear", align_corners=True)


def _inputs(b=2, h=48, w=64, seed=0):
    """NCHW float32 torch tensors of a small scene (the fixture's construction, scaled down)."""
    rng = np.random.default_rng(seed)
    noise = lambda shape, s: torch.from_numpy(rng.normal(0, s, shape).astype(np.float32))  # noqa: E731
    tgt = _smooth(rng, (b, 3, h, w), (12, 16), 0.0, 1.0)
    refs = [(tgt.roll((k, -k), (2, 3)) + noise(tgt.shape, 0.02)).clamp(0, 1) for k in (1, 2)]
    depth = _smooth(rng, (b, 1, h, w), (4, 5), 1.0, 5.0)
    ref_depths = [depth.roll((k, -k), (2, 3)) * (1 + noise(depth.shape, 0.01)) for k in (1, 2)]
    poses = [noise((b, 6), 0.01) for _ in range(2)]
    poses_inv = [-p + noise((b, 6), 0.001) for p in poses]
    K = torch.tensor([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]]).repeat(b, 1, 1)
    pseudo = depth * (1 + 0.05 * _smooth(rng, (b, 1, h, w), (3, 4), -1.0, 1.0))
    pseudo[0, :, 10:13, 20:24] = 0  # a hole
    pseudo[1, 0, rng.integers(0, h, 6), rng.integers(0, w, 6)] = 0  # scattered invalid pixels
    shapes = [(b, 8, 24, 32), (b, 8, 12, 16), (b, 16, 6, 8), (b, 16, 3, 4), (b, 32, 2, 2)]
    teacher = [noise(s, 1.0) for s in shapes]
    feats = [0.5 * t + noise(t.shape, 1.0) for t in teacher]
    return dict(tgt=tgt, refs=refs, depth=depth, ref_depths=ref_depths, poses=poses, poses_inv=poses_inv,
                K=K, pseudo=pseudo, feats=feats, teacher=teacher)  # fmt: skip


def _nhwc(t):
    return jnp.asarray(t.detach().numpy().transpose(0, 2, 3, 1))


def _nchw(a):
    return np.asarray(a).transpose(0, 3, 1, 2)


@pytest.fixture(scope="module")
def scene():
    return _inputs()


@pytest.fixture(scope="module")
def borejax_out(scene):
    """borejax's stage-2 total loss, its terms and its gradients w.r.t. (tgt_depth, ref_depths[0],
    poses[0], feats) — one jit."""
    def f(depth, ref_depth0, pose0, feats, img, refs, ref_depth1, pose1, poses_inv, K, pseudo, teacher):
        return L.total_loss(
            img, refs, depth, [ref_depth0, ref_depth1], [pose0, pose1], poses_inv, K,
            pseudo_depth=pseudo, feats=feats, teacher_feats=teacher, weights=L.LossWeights(),
        )  # fmt: skip

    s = scene
    fn = jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2, 3), has_aux=True))
    (loss, aux), grads = fn(
        _nhwc(s["depth"]), _nhwc(s["ref_depths"][0]), jnp.asarray(s["poses"][0].numpy()),
        [_nhwc(t) for t in s["feats"]], _nhwc(s["tgt"]), [_nhwc(t) for t in s["refs"]],
        _nhwc(s["ref_depths"][1]), jnp.asarray(s["poses"][1].numpy()),
        [jnp.asarray(p.numpy()) for p in s["poses_inv"]], jnp.asarray(s["K"].numpy()), _nhwc(s["pseudo"]), [_nhwc(t) for t in s["teacher"]],
    )  # fmt: skip
    return float(loss), {k: float(v) for k, v in aux.items()}, grads


def test_boundary_terms_match_borejax(scene, borejax_out):
    _, aux, _ = borejax_out
    normal, edge = T.boundary_terms(scene["depth"], scene["pseudo"], scene["K"])
    assert aux["boundary_normal"] > 0 and aux["boundary_edge"] > 0
    assert float(normal) == pytest.approx(aux["boundary_normal"], rel=1e-5)
    assert float(edge) == pytest.approx(aux["boundary_edge"], rel=1e-5)


def test_semantic_loss_matches_borejax(scene, borejax_out):
    _, aux, _ = borejax_out
    assert float(T.semantic_loss(scene["feats"], scene["teacher"])) == pytest.approx(aux["semantic"], rel=1e-5)


def test_total_loss_and_gradients_match_borejax(scene, borejax_out):
    loss_ref, aux, (g_depth, g_ref_depth, g_pose, g_feats) = borejax_out
    s = scene
    depth = s["depth"].clone().requires_grad_()
    ref_depth0 = s["ref_depths"][0].clone().requires_grad_()
    pose0 = s["poses"][0].clone().requires_grad_()
    feats = [f.clone().requires_grad_() for f in s["feats"]]
    loss, terms = T.total_loss(
        s["tgt"], s["refs"], depth, [ref_depth0, s["ref_depths"][1]], [pose0, s["poses"][1]], s["poses_inv"],
        s["K"], s["pseudo"], feats=feats, teacher_feats=s["teacher"],
    )  # fmt: skip
    assert set(terms) == {"photo", "geometry", "boundary", "semantic"}
    assert loss.item() == pytest.approx(loss_ref, rel=1e-5)
    for k in terms:
        assert aux[k] > 0, k
        assert terms[k].item() == pytest.approx(aux[k], rel=1e-5), k
    loss.backward()
    pairs = [(depth.grad, _nchw(g_depth)), (ref_depth0.grad, _nchw(g_ref_depth)), (pose0.grad, np.asarray(g_pose))]
    pairs += [(f.grad, _nchw(g)) for f, g in zip(feats, g_feats)]
    for i, (ours, ref) in enumerate(pairs):
        assert ours.shape == ref.shape, i
        assert np.abs(ref).max() > 0, i
        assert rel_err(ours, ref) < 1e-4, (i, rel_err(ours, ref))


def test_masked_lower_median_ties_and_gradient_match_borejax():
    # Repeated values: the lower median and the pixel that receives its gradient, as borejax.
    rng = np.random.default_rng(3)
    x = rng.integers(0, 5, (3, 1, 4, 6)).astype(np.float32)
    mask = rng.uniform(size=x.shape) > 0.3
    mask[2] = False  # empty: 1, no gradient
    w = rng.uniform(size=(3,)).astype(np.float32)

    xt = torch.from_numpy(x).requires_grad_()
    med = T.masked_lower_median(xt, torch.from_numpy(mask))
    (med.flatten() * torch.from_numpy(w)).sum().backward()
    med = med.detach()
    mask_j = jnp.asarray(mask.transpose(0, 2, 3, 1))
    x_j = jnp.asarray(x.transpose(0, 2, 3, 1))
    np.testing.assert_array_equal(med.numpy().ravel(), np.asarray(L.masked_lower_median(x_j, mask_j)).ravel())
    ref_grad = jax.grad(lambda a: jnp.sum(L.masked_lower_median(a, mask_j).ravel() * w))(x_j)
    np.testing.assert_array_equal(xt.grad.numpy(), _nchw(ref_grad))
    for i in range(2):  # torch.median's lower median on the valid values
        assert med[i].item() == torch.from_numpy(x[i][mask[i]]).median().item()


def test_boundary_gradients_match_borejax_float64(scene):
    # The boundary terms alone, in float64: in float32 an L1 component that is ~1e-7 from 0 can
    # take the other sign under rounding (one such pixel in this scene moves the normal term's
    # gradient by 0.6%), which is not a difference of the operators.
    depth, pseudo, K = (scene[k].double() for k in ("depth", "pseudo", "K"))
    with jax.enable_x64(True):
        args = (_nhwc(depth), _nhwc(pseudo), jnp.asarray(K.numpy()))
        term = lambda i: lambda d, p, k: L.boundary_terms(d, p, k)[i]  # noqa: E731
        refs = jax.jit(lambda *a: (jax.grad(term(0))(*a), jax.grad(term(1))(*a)))(*args)
        refs = [_nchw(g) for g in refs]
    for i, ref in enumerate(refs):
        d = depth.clone().requires_grad_()
        T.boundary_terms(d, pseudo, K)[i].backward()
        assert ref.dtype == np.float64 and np.abs(ref).max() > 0
        assert rel_err(d.grad, ref) < 1e-9, (i, rel_err(d.grad, ref))
