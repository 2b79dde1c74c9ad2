"""Surface normals from depth, Sobel boundaries, and BoRe-Depth's boundary alignment loss (eq. 7).

``L_bnd = θ · f(normals(D), normals(PD)) + ϑ · f(∂D, ∂PD)``, θ = ϑ = 0.1 (``LossWeights``), f = masked mean L1.

Pseudo depth PD comes from a large teacher network and is only known up to scale (per image),
and it may contain 0 for invalid pixels. How the loss copes:

- **Scale.** Normals are scale-invariant by construction: depth → 3D points is linear in depth,
  so scaling PD by c scales the tangent vectors by c and their cross product by c², which the
  normalisation removes. The boundary term compares Sobel magnitudes of ``D / median(D)`` and
  ``PD / median(PD)``, medians taken per image over the valid pixels; since
  ``median(c·PD) = c·median(PD)``, the term does not change when PD is multiplied by any c > 0.
  A pseudo depth proportional to D therefore gives L_bnd = 0 (to rounding). A shift (an affine
  disparity teacher converted to depth) is not removed: convert the teacher output to depth with
  its shift first.
- **Invalid pixels.** A pixel counts only if PD > 0 on its whole 3x3 neighbourhood (the support
  of both the Sobel and the gradient stencils), so holes and their rims add nothing. A mean over
  an empty mask is 0, never NaN.
- **NaN safety.** Normalisation and the Sobel magnitude use square roots whose gradient is 0 at 0,
  so constant depth (zero gradients) gives finite values and gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from borejax.geometry import backproject
from borejax.losses._util import (
    SOBEL_X,
    SOBEL_Y,
    check_nhwc,
    check_same_shape,
    correlate3x3,
    l2_normalize,
    mean_on_mask,
    min_pool3x3,
    safe_sqrt,
)
from borejax.losses.weights import LossWeights

Array = jnp.ndarray


def spatial_gradient(x: Array) -> tuple[Array, Array]:
    """Normalised 3x3 Sobel derivatives (kernels / 8) with edge replication: (d/du, d/dv), NHWC.

    This is kornia's ``spatial_gradient(mode='sobel', normalized=True)``, the operator behind its
    ``depth_to_normals``.
    """
    gx = correlate3x3(x, tuple(tuple(v / 8 for v in row) for row in SOBEL_X), "replicate")
    gy = correlate3x3(x, tuple(tuple(v / 8 for v in row) for row in SOBEL_Y), "replicate")
    return gx, gy


def depth_to_normals(depth: Array, K: Array) -> Array:
    """Unit surface normals (B, H, W, 3) of a depth map (B, H, W, 1) with intrinsics K (B, 3, 3).

    As kornia's ``depth_to_normals`` (the SC-DepthV3 fixture): back-project to 3D points, take the
    normalised Sobel derivatives of the point map along u and v, normal = (∂X/∂u) × (∂X/∂v),
    divided by max(|n|, 1e-12). For a fronto-parallel plane the normal is (0, 0, 1)·sign.
    """
    check_nhwc("depth", depth, 1)
    points = backproject(depth, K)
    du, dv = spatial_gradient(points)
    return l2_normalize(jnp.cross(du, dv), axis=-1)


def sobel_magnitude(x: Array) -> Array:
    """3x3 Sobel gradient magnitude sqrt(gx² + gy²) (unnormalised kernels, edge replication)."""
    gx = correlate3x3(x, SOBEL_X, "replicate")
    gy = correlate3x3(x, SOBEL_Y, "replicate")
    return safe_sqrt(gx * gx + gy * gy)


def _order_keys(x: Array) -> Array:
    """float32 -> uint32 keys in the same order (negative floats flipped, positive ones offset)."""
    bits = jax.lax.bitcast_convert_type(x.astype(jnp.float32), jnp.uint32)
    return jnp.where(bits >> 31 == 1, ~bits, bits | jnp.uint32(1 << 31))


def masked_lower_median(x: Array, mask: Array) -> Array:
    """Per-image lower median of ``x`` (B, H, W, 1) over ``mask`` (bool), (B, 1, 1, 1); 1 if empty.

    The value at index (n − 1) // 2 of the n valid values in sorted order, found without sorting:
    masked-out values become +inf, and a bitwise search over order-preserving integer keys finds
    the smallest key with more than (n − 1) // 2 keys at or below it (32 counting passes).
    XLA:CPU's sort is an order of magnitude slower here (forward+backward;
    BENCHMARKS.md). The result is differentiable in x: the gradient goes to the selected pixel,
    the first in raster order if several hold the median value.
    """
    b = x.shape[0]
    flat = jnp.where(mask, x, jnp.inf).reshape(b, -1)
    count = jnp.sum(mask.reshape(b, -1), axis=1)
    idx = (jnp.maximum(count - 1, 0) // 2).astype(jnp.uint32)
    keys = _order_keys(jax.lax.stop_gradient(flat))
    key = jnp.zeros((b,), jnp.uint32)
    for bit in range(31, -1, -1):
        cand = key | jnp.uint32(1 << bit)
        below = jnp.sum(keys < cand[:, None], axis=1, dtype=jnp.uint32)
        key = jnp.where(below <= idx, cand, key)  # at most idx values lie below: the median is >= cand
    first = jnp.argmax(keys == key[:, None], axis=1)
    med = jnp.take_along_axis(flat, first[:, None], axis=1)[:, 0]
    return jnp.where(count > 0, med, 1.0).reshape(b, 1, 1, 1)


def boundary_valid_mask(pseudo_depth: Array) -> Array:
    """Pixels whose 3x3 neighbourhood has valid (> 0) pseudo depth, as (B, H, W, 1) bool."""
    return min_pool3x3((pseudo_depth > 0).astype(pseudo_depth.dtype)) > 0


def boundary_terms(depth: Array, pseudo_depth: Array, K: Array) -> tuple[Array, Array]:
    """The two parts of L_bnd before weighting: (normal L1, Sobel-boundary L1), each a scalar.

    Args:
      depth: predicted depth (B, H, W, 1), > 0.
      pseudo_depth: teacher depth (B, H, W, 1), any positive scale per image, 0 = invalid.
      K: intrinsics (B, 3, 3).
    """
    check_nhwc("depth", depth, 1)
    check_same_shape("depth", depth, "pseudo_depth", pseudo_depth)
    pseudo_depth = jax.lax.stop_gradient(pseudo_depth)
    valid = boundary_valid_mask(pseudo_depth)
    pixel_valid = pseudo_depth > 0

    normal_diff = jnp.mean(
        jnp.abs(depth_to_normals(depth, K) - depth_to_normals(pseudo_depth, K)), axis=-1, keepdims=True
    )
    normal_term = mean_on_mask(normal_diff, valid, min_pixels=0)

    depth_n = depth / masked_lower_median(depth, pixel_valid)
    pseudo_n = pseudo_depth / masked_lower_median(pseudo_depth, pixel_valid)
    edge_term = mean_on_mask(jnp.abs(sobel_magnitude(depth_n) - sobel_magnitude(pseudo_n)), valid, min_pixels=0)
    return normal_term, edge_term


def boundary_loss(
    depth: Array,
    pseudo_depth: Array,
    K: Array,
    theta: float = LossWeights.theta,
    vartheta: float = LossWeights.vartheta,
) -> Array:
    """L_bnd = θ·mean|n(D) − n(PD)| + ϑ·mean|∂(D/med D) − ∂(PD/med PD)| (see the module docstring)."""
    normal_term, edge_term = boundary_terms(depth, pseudo_depth, K)
    return theta * normal_term + vartheta * edge_term


def normal_l1_loss(pred_normal: Array, pseudo_normal: Array, mask: Array | None = None) -> Array:
    """SC-DepthV3's normal matching loss: mean |n_pred − n_pseudo| over pixels and channels.

    ``mask`` (B, H, W, 1) restricts the mean to some pixels (e.g. :func:`boundary_valid_mask` of
    a pseudo depth with invalid zeros); None = all pixels, as the original.
    """
    check_same_shape("pred_normal", pred_normal, "pseudo_normal", pseudo_normal)
    diff = jnp.abs(pred_normal - jax.lax.stop_gradient(pseudo_normal))
    if mask is None:
        return jnp.mean(diff)
    return mean_on_mask(diff, mask, min_pixels=0)
