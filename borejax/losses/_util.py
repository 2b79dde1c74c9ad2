"""Small shared pieces of the losses: shape checks, NaN-safe arithmetic, filters (NHWC)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

Array = jnp.ndarray

# Sobel kernels as cross-correlation weights (rows = y, columns = x): x grows to the right,
# y grows downwards for ``SOBEL_X``; ``SOBEL_Y_UP`` is the lineage's ranking-loss kernel, whose
# y derivative points upwards.
SOBEL_X = ((-1.0, 0.0, 1.0), (-2.0, 0.0, 2.0), (-1.0, 0.0, 1.0))
SOBEL_Y = ((-1.0, -2.0, -1.0), (0.0, 0.0, 0.0), (1.0, 2.0, 1.0))
SOBEL_Y_UP = ((1.0, 2.0, 1.0), (0.0, 0.0, 0.0), (-1.0, -2.0, -1.0))


def check_same_shape(name_a: str, a: Array, name_b: str, b: Array) -> None:
    if tuple(a.shape) != tuple(b.shape):
        raise ValueError(
            f"{name_a} has shape {tuple(a.shape)} but {name_b} has shape {tuple(b.shape)}; they must match"
        )


def check_nhwc(name: str, x: Array, channels: int | None = None) -> None:
    if x.ndim != 4 or (channels is not None and x.shape[-1] != channels):
        c = "C" if channels is None else str(channels)
        raise ValueError(f"{name} must have shape (B, H, W, {c}), got {tuple(x.shape)}")


def safe_div(num: Array, den: Array) -> Array:
    """num / den, and 0 (with zero gradient) where den == 0."""
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def safe_sqrt(x: Array) -> Array:
    """sqrt(x) for x >= 0 whose gradient at 0 is 0 instead of inf (so constant inputs give no NaN)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def l2_normalize(x: Array, axis: int = -1, eps: float = 1e-12) -> Array:
    """x / max(||x||, eps) along ``axis`` (torch's F.normalize), NaN-free gradient at x = 0."""
    norm = safe_sqrt(jnp.sum(x * x, axis=axis, keepdims=True))
    return x / jnp.maximum(norm, eps)


def mean_on_mask(values: Array, mask: Array, min_pixels: float = 100.0) -> Array:
    """Mean of ``values`` over ``mask`` (broadcast to values' shape), 0 when the mask has
    ``min_pixels`` or fewer pixels (the lineage's rule; it also keeps an empty mask NaN-free)."""
    mask = jnp.broadcast_to(mask, values.shape).astype(values.dtype)
    count = jnp.sum(mask)
    total = jnp.sum(values * mask)
    enough = count > min_pixels
    return jnp.where(enough, total / jnp.where(enough, count, 1.0), 0.0)


def box_mean(x: Array, k: int) -> Array:
    """k x k mean over VALID windows of an NHWC array (separable sums, then one division)."""
    s = lax.reduce_window(x, np.zeros((), x.dtype), lax.add, (1, k, 1, 1), (1, 1, 1, 1), "VALID")
    s = lax.reduce_window(s, np.zeros((), x.dtype), lax.add, (1, 1, k, 1), (1, 1, 1, 1), "VALID")
    return s / (k * k)


def correlate3x3(x: Array, kernel, padding: str = "VALID") -> Array:
    """Per-channel 3x3 cross-correlation (NHWC). ``padding``: 'VALID', 'replicate' or 'zeros'."""
    if padding == "replicate":
        x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    elif padding == "zeros":
        x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    elif padding != "VALID":
        raise ValueError(f"padding must be 'VALID', 'replicate' or 'zeros', got {padding!r}")
    h, w = x.shape[1] - 2, x.shape[2] - 2
    out = None
    # Written as 9 shifted, weighted slices: exact, cheap for 3x3 and free of conv layout issues.
    for i in range(3):
        for j in range(3):
            wgt = kernel[i][j]
            if wgt == 0:
                continue
            term = x[:, i : i + h, j : j + w, :] * wgt
            out = term if out is None else out + term
    return out


def min_pool3x3(x: Array) -> Array:
    """3x3 minimum with edge replication (erodes a {0,1} mask by one pixel)."""
    x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    return lax.reduce_window(x, np.array(np.inf, x.dtype), lax.min, (1, 3, 3, 1), (1, 1, 1, 1), "VALID")


def max_pool3x3_zeros(x: Array) -> Array:
    """3x3 maximum with zero padding (dilates a {0,1} mask by one pixel)."""
    x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return lax.reduce_window(x, np.array(-np.inf, x.dtype), lax.max, (1, 3, 3, 1), (1, 1, 1, 1), "VALID")
