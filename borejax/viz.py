"""Colour-mapping of depth maps for humans (infer's png output, the trainer's TensorBoard images).

Example::

    from borejax.viz import colorize
    rgb = colorize(depth)            # (H, W, 3) uint8, RGB order
    cv2.imwrite("d.png", rgb[..., ::-1])   # cv2 wants BGR

Near is bright, far is dark when colour-mapping *inverse* depth (``disp``), which is what
depth visualisations usually show; pass ``invert=True`` for that look on a depth map.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["colorize"]


@functools.lru_cache(maxsize=16)
def _lut(cmap: str) -> np.ndarray:
    """256-entry uint8 RGB table of a matplotlib colormap (cached: every frame of a video asks for it)."""
    import matplotlib

    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError as exc:
        raise ValueError(f"unknown colormap {cmap!r}; use a matplotlib name such as 'magma'") from exc
    rgba = cm(np.linspace(0.0, 1.0, 256))
    return np.round(rgba[:, :3] * 255.0).astype(np.uint8)


def colorize(
    depth,
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = "magma",
    invert: bool = False,
) -> np.ndarray:
    """Colour-map a depth (or disp) map to an RGB uint8 image.

    Args:
      depth: (H, W) or (H, W, 1) array (numpy or jax). Non-finite and non-positive values count
        as invalid and are drawn black.
      vmin, vmax: value range mapped to the ends of the colormap. ``None`` uses the 2nd / 98th
        percentile of the valid values, so a few outliers do not wash the image out.
      cmap: matplotlib colormap name.
      invert: colour-map ``1 / depth`` instead (near = bright with "magma").

    Returns:
      (H, W, 3) uint8 array in RGB order.
    """
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"colorize expects a (H, W) or (H, W, 1) map, got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    if invert:
        d = np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0)
    if vmin is None or vmax is None:
        if valid.any():
            lo, hi = np.percentile(d[valid], [2.0, 98.0])
        else:
            lo, hi = 0.0, 1.0
        vmin = float(lo) if vmin is None else vmin
        vmax = float(hi) if vmax is None else vmax
    scale = 1.0 / max(float(vmax) - float(vmin), 1e-12)
    t = np.clip((np.where(valid, d, vmin) - vmin) * scale, 0.0, 1.0)
    rgb = _lut(cmap)[np.round(t * 255.0).astype(np.int32)]
    rgb[~valid] = 0
    return rgb
