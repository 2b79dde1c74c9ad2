"""A camera frame as the network takes it, and the network's depth brought back to the frame.

The one body of this preparation: borejax's training data (`borejax.data.transforms`), infer,
evaluation, the export's int8 calibration and `borejax_deploy.DepthEstimator` all call it, so a
frame reaches the network in the same pixels everywhere.

- :func:`input_box`: the part of the frame the network sees, all of it or (``crop``) its largest
  centred window of the network's aspect ratio (:func:`centre_crop_box`);
- :func:`network_input`: that part resized to the network size (area averaging when shrinking,
  bilinear when enlarging), float32 RGB in [0, 1];
- :func:`resize_back`: the network's depth resized bilinearly to the box's size;
- :func:`crop_intrinsics`: the camera K of the box.

Pixel centres sit at integer coordinates (the convention of borejax.geometry). OpenCV is imported
where it is used, so that a board's own OpenCV build serves (none is a dependency here).
"""

from __future__ import annotations

import numpy as np

__all__ = ["centre_crop_box", "input_box", "resize", "network_input", "resize_back", "crop_intrinsics"]


def centre_crop_box(h0: int, w0: int, height: int, width: int) -> tuple[int, int, int, int]:
    """(y0, x0, h, w): the largest centred window of an h0 x w0 image with the aspect ratio of
    height x width (so that resizing it to height x width keeps pixels square)."""
    if w0 * height > h0 * width:  # wider than the output: cut the sides
        h, w = h0, min(w0, round(h0 * width / height))
    else:
        h, w = min(h0, round(w0 * height / width)), w0
    return (h0 - h) // 2, (w0 - w) // 2, h, w


def input_box(image: np.ndarray, height: int, width: int, crop: bool) -> tuple[int, int, int, int]:
    """(y0, x0, h, w) of the part of ``image`` the network sees: all of it, or with ``crop`` its
    largest centred window of the network's aspect ratio."""
    if crop:
        return centre_crop_box(*image.shape[:2], height, width)
    return (0, 0, *image.shape[:2])


def resize(array: np.ndarray, height: int, width: int, nearest: bool = False) -> np.ndarray:
    """Resize an (H, W) or (H, W, C) array to (height, width): area averaging when shrinking (no
    aliasing), bilinear when enlarging, exact nearest-neighbour sampling with ``nearest`` (depth
    and labels: no mixing of values across edges). An array already at that size is returned as is."""
    import cv2

    h, w = array.shape[:2]
    if (h, w) == (height, width):
        return array
    if nearest:
        interp = cv2.INTER_NEAREST_EXACT
    elif height <= h and width <= w:
        interp = cv2.INTER_AREA
    else:
        interp = cv2.INTER_LINEAR
    return cv2.resize(array, (width, height), interpolation=interp)


def network_input(image: np.ndarray, height: int, width: int, crop: bool = False) -> np.ndarray:
    """An RGB uint8 frame as the network takes it: (height, width, 3) float32 in [0, 1], cut to
    :func:`input_box` and resized (area when shrinking, bilinear when enlarging)."""
    y0, x0, h, w = input_box(image, height, width, crop)
    return resize(image[y0:y0 + h, x0:x0 + w], height, width).astype(np.float32) / np.float32(255.0)


def resize_back(depth: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """The network's (height, width) depth at the size of ``box`` (:func:`input_box`'s), bilinearly:
    float32 (h, w), the depth of the frame's pixels the network saw."""
    import cv2

    _, _, h, w = box
    return cv2.resize(np.ascontiguousarray(depth, np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


def crop_intrinsics(K: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """K (float64) of the window of an image that starts at column x0, row y0."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return K
