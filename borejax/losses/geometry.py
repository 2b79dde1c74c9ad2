"""Geometric consistency (paper eq. 6, SC-Depth): agreement of the two depth maps after warping."""

from __future__ import annotations

import jax.numpy as jnp

from borejax.losses._util import check_same_shape, mean_on_mask, safe_div

Array = jnp.ndarray


def depth_inconsistency(computed_depth: Array, projected_depth: Array) -> Array:
    """Per-pixel ``|D_comp − D_proj| / (D_comp + D_proj)`` (B, H, W, 1), in [0, 1] for positive depths.

    ``computed_depth`` is the target depth carried into the reference camera, ``projected_depth``
    the reference depth sampled at the projection (both from :func:`borejax.geometry.inverse_warp`).
    Where the sum is 0 (never for valid depths) the value is 0 instead of NaN.
    """
    check_same_shape("computed_depth", computed_depth, "projected_depth", projected_depth)
    return safe_div(jnp.abs(computed_depth - projected_depth), computed_depth + projected_depth)


def geometry_consistency_loss(
    computed_depth: Array, projected_depth: Array, mask: Array, min_pixels: float = 100.0
) -> Array:
    """L_geo: the mean of :func:`depth_inconsistency` over ``mask`` (0 if it has <= min_pixels pixels)."""
    return mean_on_mask(depth_inconsistency(computed_depth, projected_depth), mask, min_pixels)
