"""Camera geometry for self-supervised depth: poses, back-projection, projection, sampling, warping.

All functions are pure, jit-able and differentiable, and work on NHWC arrays of any H, W.

Conventions (those of the SC-Depth lineage, pinned by ``golden/losses_sc_depth.npz``):

- A pose 6-vector is ``(tx, ty, tz, rx, ry, rz)``: a translation and Euler angles in radians,
  with ``R = Rx(rx) @ Ry(ry) @ Rz(rz)``. A pose named ``T_ref_tgt`` / "target→reference" maps a
  point in target-camera coordinates to reference-camera coordinates: ``X_ref = R @ X_tgt + t``.
- Pixel ``(u, v)`` is (column, row) with integer pixel centres; ``K`` is the 3x3 pinhole matrix.
- Images are sampled bilinearly with zeros outside the image.
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp

Array = jnp.ndarray

# The lineage divides by (z + 1e-7). We additionally floor z at Z_MIN before that division so a
# point on or behind the camera plane gives a finite (far outside, hence zero-reading) sample
# instead of inf/NaN; for every point in front of the camera (z >= Z_MIN) this changes nothing.
Z_EPS = 1e-7
Z_MIN = 1e-3

Sampling = Literal["lineage", "exact"]


def _check_shape(name: str, x: Array, expected: tuple) -> None:
    """Raise ValueError unless ``x.shape`` matches ``expected`` (None = any size)."""
    ok = x.ndim == len(expected) and all(e is None or e == s for e, s in zip(expected, x.shape))
    if not ok:
        pretty = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name} must have shape {pretty}, got {tuple(x.shape)}")


def _check_same(name_a: str, a_shape: tuple, name_b: str, b_shape: tuple) -> None:
    if tuple(a_shape) != tuple(b_shape):
        raise ValueError(
            f"{name_a} has shape {tuple(a_shape)} but {name_b} has shape {tuple(b_shape)}; they must match"
        )


def euler2mat(angles: Array) -> Array:
    """Euler angles (B, 3) = (rx, ry, rz) in radians → rotation matrices (B, 3, 3), R = Rx·Ry·Rz."""
    _check_shape("angles", angles, (None, 3))
    x, y, z = angles[:, 0], angles[:, 1], angles[:, 2]
    zeros = jnp.zeros_like(x)
    ones = jnp.ones_like(x)
    cx, sx, cy, sy, cz, sz = jnp.cos(x), jnp.sin(x), jnp.cos(y), jnp.sin(y), jnp.cos(z), jnp.sin(z)
    rot_x = jnp.stack([ones, zeros, zeros, zeros, cx, -sx, zeros, sx, cx], axis=-1).reshape(-1, 3, 3)
    rot_y = jnp.stack([cy, zeros, sy, zeros, ones, zeros, -sy, zeros, cy], axis=-1).reshape(-1, 3, 3)
    rot_z = jnp.stack([cz, -sz, zeros, sz, cz, zeros, zeros, zeros, ones], axis=-1).reshape(-1, 3, 3)
    return (rot_x @ rot_y) @ rot_z


def pose_vec2mat(pose: Array) -> Array:
    """Pose vectors (B, 6) = (tx, ty, tz, rx, ry, rz) → [R | t] matrices (B, 3, 4)."""
    _check_shape("pose", pose, (None, 6))
    rot = euler2mat(pose[:, 3:])
    return jnp.concatenate([rot, pose[:, :3, None]], axis=2)


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> tuple[Array, Array]:
    """Integer pixel centres as float arrays ``(u, v)``, each (H, W): u = column, v = row."""
    v, u = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij")
    return u, v


def backproject(depth: Array, K: Array) -> Array:
    """Depth (B, H, W, 1) and intrinsics K (B, 3, 3) → camera-frame points (B, H, W, 3).

    Pixel (u, v) with depth z maps to ((u − cx)/fx · z, (v − cy)/fy · z, z), as kornia's
    ``depth_to_3d`` (the lineage's back-projection) computes it.
    """
    _check_shape("depth", depth, (None, None, None, 1))
    _check_shape("K", K, (depth.shape[0], 3, 3))
    _, h, w, _ = depth.shape
    u, v = pixel_grid(h, w, depth.dtype)
    fx = K[:, 0, 0][:, None, None]
    fy = K[:, 1, 1][:, None, None]
    cx = K[:, 0, 2][:, None, None]
    cy = K[:, 1, 2][:, None, None]
    z = depth[..., 0]
    x = (u[None] - cx) / fx * z
    y = (v[None] - cy) / fy * z
    return jnp.stack([x, y, z], axis=-1)


def project(points: Array, K: Array, T: Array | None = None) -> tuple[Array, Array]:
    """Project camera points (B, H, W, 3) through ``K @ [R | t]`` (T: (B, 3, 4), None = identity).

    Returns ``(uv, z)``: pixel coordinates (B, H, W, 2) (u = column, v = row) and the depth z of
    the transformed points (B, H, W, 1). The division is by ``max(z, 1e-3) + 1e-7``: the lineage's
    ``z + 1e-7`` for points in front of the camera, finite for the others.
    """
    _check_shape("points", points, (None, None, None, 3))
    b = points.shape[0]
    _check_shape("K", K, (b, 3, 3))
    if T is None:
        P = jnp.concatenate([K, jnp.zeros((b, 3, 1), K.dtype)], axis=2)
    else:
        _check_shape("T", T, (b, 3, 4))
        P = K @ T
    # Homogeneous product P @ [X; 1] written out, so the 4th coordinate costs no concatenation.
    cam = jnp.einsum("bij,bhwj->bhwi", P[:, :, :3], points) + P[:, None, None, :, 3]
    z = cam[..., 2:3]
    uv = cam[..., :2] / (jnp.maximum(z, Z_MIN) + Z_EPS)
    return uv, z


def lineage_sample_coords(uv: Array, height: int, width: int) -> Array:
    """Map projected pixel coordinates to the positions the lineage actually samples.

    SC-Depth normalises with ``2·u/(W−1) − 1`` (the align_corners=True convention) but then calls
    ``grid_sample(align_corners=False)``, which un-normalises with ``((g + 1)·W − 1)/2``. The net
    effect is that a point projecting to column u is read at ``u·W/(W−1) − 1/2`` (rows likewise):
    a stretch that shifts samples by −0.5 px at the left/top edge up to +0.5 px at the right/bottom.
    The float operations are done in the lineage's order so results agree to rounding.
    """
    u = uv[..., 0] / (width - 1)
    v = uv[..., 1] / (height - 1)
    gu = (u - 0.5) * 2
    gv = (v - 0.5) * 2
    su = ((gu + 1) * width - 1) / 2
    sv = ((gv + 1) * height - 1) / 2
    return jnp.stack([su, sv], axis=-1)


def bilinear_sample(img: Array, coords: Array) -> tuple[Array, Array]:
    """Sample ``img`` (B, H, W, C) at continuous pixel positions ``coords`` (B, h, w, 2) = (x, y).

    Integer positions are pixel centres (x = column). Each of the 4 bilinear taps that falls
    outside the image reads 0 (grid_sample's ``padding_mode='zeros'``). Returns the samples
    (B, h, w, C) and an in-bounds mask (B, h, w, 1): 1 where the position lies inside
    [0, W−1] x [0, H−1], i.e. the sample does not depend on the zero padding.
    """
    _check_shape("img", img, (None, None, None, None))
    _check_shape("coords", coords, (img.shape[0], None, None, 2))
    b, h_in, w_in, c = img.shape
    _, h, w, _ = coords.shape
    # Clipping to [-2, size+1] keeps integer conversion safe for far-away points; every tap it
    # alters was already outside the image, so values and gradients are unchanged.
    x = jnp.clip(coords[..., 0], -2.0, w_in + 1.0)
    y = jnp.clip(coords[..., 1], -2.0, h_in + 1.0)
    x0f = jnp.floor(x)
    y0f = jnp.floor(y)
    x1f = x0f + 1
    y1f = y0f + 1
    w_nw = (x1f - x) * (y1f - y)
    w_ne = (x - x0f) * (y1f - y)
    w_sw = (x1f - x) * (y - y0f)
    w_se = (x - x0f) * (y - y0f)
    x0 = x0f.astype(jnp.int32)
    y0 = y0f.astype(jnp.int32)
    x1 = x0 + 1
    y1 = y0 + 1
    flat = img.reshape(b, h_in * w_in, c)

    def tap(xi, yi, weight):
        inside = (xi >= 0) & (xi < w_in) & (yi >= 0) & (yi < h_in)
        idx = jnp.clip(yi, 0, h_in - 1) * w_in + jnp.clip(xi, 0, w_in - 1)
        vals = jnp.take_along_axis(flat, idx.reshape(b, h * w, 1), axis=1).reshape(b, h, w, c)
        return vals * jnp.where(inside, weight, 0.0)[..., None]

    out = tap(x0, y0, w_nw) + tap(x1, y0, w_ne) + tap(x0, y1, w_sw) + tap(x1, y1, w_se)
    in_bounds = (x >= 0) & (x <= w_in - 1) & (y >= 0) & (y <= h_in - 1)
    return out, in_bounds[..., None].astype(img.dtype)


def inverse_warp(
    ref_img: Array,
    tgt_depth: Array,
    ref_depth: Array,
    pose: Array,
    K: Array,
    *,
    sampling: Sampling = "lineage",
) -> tuple[Array, Array, Array, Array]:
    """Warp the reference view onto the target image plane.

    Args:
      ref_img: reference image (B, H, W, C), usually C = 3.
      tgt_depth: target depth (B, H, W, 1).
      ref_depth: reference depth (B, H, W, 1), sampled like the image.
      pose: (B, 6) target→reference pose ``T_ref_tgt`` (tx, ty, tz, rx, ry, rz), R = Rx·Ry·Rz.
      K: (B, 3, 3) intrinsics, shared by both views.
      sampling: ``"lineage"`` (default) reproduces SC-Depth exactly: a target pixel projecting to
        (u, v) in the reference view is read at (u·W/(W−1) − ½, v·H/(H−1) − ½), the result of its
        align_corners mismatch (see :func:`lineage_sample_coords`); about 2% of samples then fall
        outside the image and read 0. ``"exact"`` reads at (u, v), so an identity pose warps an
        image onto itself.

    Returns:
      ``(warped_img, projected_depth, computed_depth, valid_mask)``:
      warped_img (B, H, W, C) the reference image sampled at the projections (zeros outside);
      projected_depth (B, H, W, 1) the reference depth sampled the same way;
      computed_depth (B, H, W, 1) the z of the target points in the reference camera;
      valid_mask (B, H, W, 1) float, 1 where the point lies in front of the reference camera
      (z >= 1e-3) and its sample position is inside the image. The SC-Depth losses do not use
      this mask (they keep pixels whose warped colour is non-zero), so parity is unaffected.
    """
    _check_shape("ref_img", ref_img, (None, None, None, None))
    b, h, w, _ = ref_img.shape
    _check_shape("tgt_depth", tgt_depth, (None, None, None, None))
    _check_same("tgt_depth", tgt_depth.shape, "ref_img[..., :1]", (b, h, w, 1))
    _check_same("ref_depth", ref_depth.shape, "tgt_depth", tgt_depth.shape)
    _check_shape("pose", pose, (b, 6))
    _check_shape("K", K, (b, 3, 3))
    if sampling not in ("lineage", "exact"):
        raise ValueError(f"sampling must be 'lineage' or 'exact', got {sampling!r}")

    points = backproject(tgt_depth, K)
    uv, computed_depth = project(points, K, pose_vec2mat(pose))
    coords = lineage_sample_coords(uv, h, w) if sampling == "lineage" else uv
    # One gather pass for image and depth together.
    sampled, in_bounds = bilinear_sample(jnp.concatenate([ref_img, ref_depth], axis=-1), coords)
    warped_img = sampled[..., :-1]
    projected_depth = sampled[..., -1:]
    valid_mask = in_bounds * (computed_depth >= Z_MIN).astype(in_bounds.dtype)
    return warped_img, projected_depth, computed_depth, valid_mask
