"""Resize, random scale-crop and horizontal flip of a training sample, with K kept consistent.

Pixel convention (the one `borejax.geometry` projects with): pixel (u = column, v = row) has its
centre at integer coordinates. OpenCV's resize maps centres as u' = (u + 0.5)·s − 0.5, so a resize by
s gives fx' = s·fx, cx' = (cx + 0.5)·s − 0.5; a crop at (x0, y0) gives cx' = cx − x0; a horizontal
flip of a W-wide image gives cx' = W − 1 − cx (and negates the skew): the flipped image is the view
of the mirrored scene (x → −x), so fx stays positive. All frames of a sample share one set of
augmentation parameters, so the relative geometry between them stays exact (mirrored, for a flip).

Images are resized with area averaging when shrinking (no aliasing) and bilinearly when enlarging;
pseudo depth and labels are resized with exact nearest-neighbour sampling (no mixing of values
across depth edges or classes).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

# One body for the crop window, the resize and the K of a crop: the deployed predictor's.
from borejax_deploy.prepare import centre_crop_box, crop_intrinsics, resize

__all__ = ["SCALE_RANGE", "Augment", "sample_augment", "scale_intrinsics", "crop_intrinsics", "centre_crop_box",
           "flip_intrinsics", "resize", "transform_sample"]

SCALE_RANGE = (1.0, 1.15)


@dataclasses.dataclass(frozen=True)
class Augment:
    """Augmentation of one sample: scale factors (>= 1) of the network-size image before the crop,
    crop position as a fraction of the available margin, and whether to flip."""

    scale_x: float = 1.0
    scale_y: float = 1.0
    crop_x: float = 0.0
    crop_y: float = 0.0
    flip: bool = False


def sample_augment(rng: np.random.Generator, *, scale_range: tuple[float, float] = SCALE_RANGE,
                   flip_prob: float = 0.5) -> Augment:
    """Random flip and independent x / y scales in `scale_range`, then a uniformly placed crop."""
    sx, sy = rng.uniform(*scale_range, size=2)
    cx, cy = rng.uniform(0.0, 1.0, size=2)
    return Augment(float(sx), float(sy), float(cx), float(cy), bool(rng.uniform() < flip_prob))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K after resizing the image by (sx, sy) (OpenCV half-pixel centre mapping)."""
    K = np.array(K, dtype=np.float64)
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1] *= sy
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """K after mirroring a `width`-wide image left-right (u -> W - 1 - u)."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] = width - 1 - K[0, 2]
    K[0, 1] = -K[0, 1]
    return K


def transform_sample(images: Sequence[np.ndarray], K: np.ndarray, height: int, width: int,
                     augment: Augment | None = None, nearest: Sequence[np.ndarray] = ()):
    """Bring all frames of a sample (same stored size) to the network size (height, width).

    Without `augment`: a plain resize. With it: resize to (round(height·scale_y), round(width·scale_x)),
    crop (height, width) at the sampled position, flip if asked. Returns (images, K, nearest maps),
    with K (float64) describing the output pixels."""
    h0, w0 = images[0].shape[:2]
    for img in list(images) + list(nearest):
        if img.shape[:2] != (h0, w0):
            raise ValueError(f"all frames and maps of a sample must share one size, got {img.shape[:2]} and {(h0, w0)}")
    aug = augment or Augment()
    h1 = max(height, int(round(height * aug.scale_y)))
    w1 = max(width, int(round(width * aug.scale_x)))
    K = scale_intrinsics(K, w1 / w0, h1 / h0)
    x0 = int(round(aug.crop_x * (w1 - width)))
    y0 = int(round(aug.crop_y * (h1 - height)))
    K = crop_intrinsics(K, x0, y0)

    def apply(a: np.ndarray, near: bool) -> np.ndarray:
        a = resize(a, h1, w1, nearest=near)[y0 : y0 + height, x0 : x0 + width]
        return np.ascontiguousarray(a[:, ::-1] if aug.flip else a)

    out_images = [apply(img, False) for img in images]
    out_nearest = [apply(m, True) for m in nearest]
    if aug.flip:
        K = flip_intrinsics(K, width)
    return out_images, K, out_nearest
