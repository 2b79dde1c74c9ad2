"""Evaluation metrics (numpy): depth errors as SC-Depth computes them, and the iBims-1 depth
boundary error.

``depth_errors`` reproduces ``compute_errors`` of SC-Depth / BoRe-Depth (pinned by
``golden/metrics_sc_depth.npz``); ``depth_boundary_error`` reproduces
``compute_depth_boundary_error`` of the iBims-1 evaluation script v0.9 (``golden/dbe_ibims.npz``).
"""

from __future__ import annotations

import math
import warnings
from typing import Mapping

import numpy as np
from scipy import ndimage
from skimage import feature

METRIC_NAMES = ("abs_diff", "abs_rel", "sq_rel", "log10", "rmse", "rmse_log", "a1", "a2", "a3")
DBE_NAMES = ("dbe_acc", "dbe_comp")

MIN_DEPTH = 0.1
# Caps per dataset (metres). Other datasets: no crop, cap ``GENERIC_MAX_DEPTH`` unless the
# caller passes ``max_depth`` — 80 m keeps every indoor and most outdoor ground truth.
MAX_DEPTH = {"nyu": 10.0, "kitti": 80.0, "ddad": 200.0}
GENERIC_MAX_DEPTH = 80.0
NYU_CROP = (45, 471, 41, 601)  # rows 45:471, columns 41:601 of the 480x640 ground truth
KITTI_GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)  # fractions of H, H, W, W

DBE_SIGMA = math.sqrt(2.0)
DBE_LOW, DBE_HIGH = 0.15, 0.3
DBE_MAX_DIST = 10.0


# ------------------------------------------------------------------------------ depth errors


def resize_bilinear(x: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize of (B, h, w) float32 maps to (B, height, width), exactly as PyTorch's
    ``F.interpolate(mode='bilinear', align_corners=False)`` (half-pixel centres, source index
    clamped at 0, float32 weights, x interpolated first then y)."""
    x = np.asarray(x, np.float32)
    _, h, w = x.shape

    def axis(n_in: int, n_out: int):
        scale = np.float32(n_in) / np.float32(n_out)
        src = scale * (np.arange(n_out, dtype=np.float32) + np.float32(0.5)) - np.float32(0.5)
        src = np.maximum(src, np.float32(0.0))
        i0 = src.astype(np.int64)
        lam1 = np.clip(src - i0.astype(np.float32), 0, 1).astype(np.float32)
        lam0 = np.float32(1.0) - lam1
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, lam0, lam1

    y0, y1, hy0, hy1 = axis(h, height)
    x0, x1, wx0, wx1 = axis(w, width)
    top = x[:, y0][:, :, x0] * wx0 + x[:, y0][:, :, x1] * wx1
    bottom = x[:, y1][:, :, x0] * wx0 + x[:, y1][:, :, x1] * wx1
    return (top * hy0[:, None] + bottom * hy1[:, None]).astype(np.float32)


def eval_crop(dataset: str, height: int, width: int) -> np.ndarray:
    """(H, W) bool crop of the evaluation protocol: NYU's [45:471, 41:601], KITTI's Garg crop,
    everything for other datasets."""
    crop = np.zeros((height, width), bool)
    if dataset == "nyu":
        r0, r1, c0, c1 = NYU_CROP
        crop[r0:r1, c0:c1] = True
    elif dataset == "kitti":
        fy0, fy1, fx0, fx1 = KITTI_GARG_CROP
        crop[int(fy0 * height) : int(fy1 * height), int(fx0 * width) : int(fx1 * width)] = True
    else:
        crop[:] = True
    return crop


def _lower_median(x: np.ndarray) -> np.float32:
    """torch.median: for an even count, the lower of the two middle values."""
    k = (x.size - 1) // 2
    return np.partition(x, k)[k]


def _as_bhw(name: str, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim == 4 and x.shape[-1] == 1:
        x = x[..., 0]
    if x.ndim != 3:
        raise ValueError(f"{name} must have shape (B, H, W, 1) or (B, H, W), got {x.shape}")
    return x.astype(np.float32)


def depth_errors_per_image(
    gt: np.ndarray,
    pred: np.ndarray,
    dataset: str,
    median_scaling: bool = True,
    *,
    min_depth: float = MIN_DEPTH,
    max_depth: float | None = None,
) -> np.ndarray:
    """The nine metrics per image, (B, 9) float32 in :data:`METRIC_NAMES` order.

    A row is NaN for an image without valid ground truth. See :func:`depth_errors`.
    """
    gt = _as_bhw("gt", gt)
    pred = _as_bhw("pred", pred)
    if gt.shape[0] != pred.shape[0]:
        raise ValueError(f"gt has shape {gt.shape} but pred has shape {pred.shape}; batch sizes differ")
    b, h, w = gt.shape
    if pred.shape[1:] != (h, w):
        pred = resize_bilinear(pred, h, w)
    if max_depth is None:
        max_depth = MAX_DEPTH.get(dataset, GENERIC_MAX_DEPTH)
    lo, hi = np.float32(min_depth), np.float32(max_depth)
    crop = eval_crop(dataset, h, w)
    out = np.full((b, len(METRIC_NAMES)), np.nan, np.float32)
    for i in range(b):
        valid = (gt[i] > lo) & (gt[i] < hi) & crop
        if not valid.any():
            continue
        g = gt[i][valid]
        p = pred[i][valid]
        if median_scaling:
            # Same float32 order as the original: (p · median(g)) / median(p).
            p = p * _lower_median(g) / _lower_median(p)
        p = np.clip(p, lo, hi)
        thresh = np.maximum(g / p, p / g)
        diff = g - p
        out[i] = [
            np.mean(np.abs(diff)),
            np.mean(np.abs(diff) / g),
            np.mean(diff**2 / g),
            np.mean(np.abs(np.log10(g) - np.log10(p))),
            np.sqrt(np.mean(diff**2)),
            np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
            np.mean(thresh < 1.25),
            np.mean(thresh < 1.25**2),
            np.mean(thresh < 1.25**3),
        ]
    return out


def depth_errors(
    gt: np.ndarray,
    pred: np.ndarray,
    dataset: str,
    median_scaling: bool = True,
    *,
    min_depth: float = MIN_DEPTH,
    max_depth: float | None = None,
) -> dict[str, float]:
    """Depth metrics of a batch, as SC-Depth's ``compute_errors``.

    Args:
      gt: (B, H, W) ground truth in metres, 0 = invalid.
      pred: (B, h, w, 1) (or (B, h, w)) predicted depth, resized to (H, W) bilinearly
        (align_corners=False) when the sizes differ.
      dataset: "nyu" (crop rows 45:471, columns 41:601, cap 10 m), "kitti" (Garg crop, cap 80 m),
        "ddad" (no crop, cap 200 m) or any other name (no crop, cap ``max_depth``, default 80 m).
      median_scaling: scale each prediction by median(gt)/median(pred) over its valid pixels
        (lower medians, as torch.median); off for metric-scale models.
      min_depth: valid ground truth is > min_depth (0.1 m); max_depth overrides the cap.

    Valid pixels: min_depth < gt < max_depth inside the crop; predictions are clamped to
    [min_depth, max_depth] after scaling. Each metric is computed per image in float32, summed
    over the images in float32 and divided by their number; images without valid ground truth
    are left out of the mean (NaN if no image has any).

    Returns:
      dict with keys :data:`METRIC_NAMES` (a1..a3 are δ < 1.25, 1.25², 1.25³).
    """
    per_image = depth_errors_per_image(
        gt, pred, dataset, median_scaling, min_depth=min_depth, max_depth=max_depth
    )
    rows = per_image[~np.isnan(per_image).any(axis=1)]
    if rows.shape[0] == 0:
        return {k: float("nan") for k in METRIC_NAMES}
    sums = np.zeros(len(METRIC_NAMES), np.float32)
    for row in rows:  # sequential float32 accumulation, as the original's `+=` over images
        sums = (sums + row).astype(np.float32)
    return {k: float(s) / rows.shape[0] for k, s in zip(METRIC_NAMES, sums)}


# ----------------------------------------------------------------------- depth boundary error


def _normalize_depth(depth: np.ndarray) -> np.ndarray:
    """float32 copy with 0 → NaN, shifted and scaled to [0, 1] over the valid pixels."""
    x = np.asarray(depth).astype(np.float32)
    x[x == 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-invalid maps stay all-NaN
        x = x - np.nanmin(x)
        x = x / np.nanmax(x)
    return x


def _canny(normalized: np.ndarray) -> np.ndarray:
    return feature.canny(normalized, sigma=DBE_SIGMA, low_threshold=DBE_LOW, high_threshold=DBE_HIGH)


def edges_from_depth(depth: np.ndarray) -> np.ndarray:
    """Boundary map (H, W) bool of a depth map (H, W), 0 = invalid: Canny (σ = √2, absolute
    thresholds 0.15 / 0.3) on the depth normalised to [0, 1] over its valid pixels.

    The same extraction the iBims-1 script applies to predictions; used to make ground-truth
    edges from ground-truth depth for datasets without edge labels (NYU, KITTI, synthetic).
    Invalid pixels are NaN for Canny, so holes add no edges of their own.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    return _canny(_normalize_depth(depth))


def boundary_error_from_edges(edges_gt: np.ndarray, edges_est: np.ndarray) -> tuple[float, float]:
    """The distance part of ε_DBE for given predicted edges: (accuracy, completeness) in pixels.

    accuracy = mean distance to the nearest GT edge over predicted edges within 10 px of one
    (10 if there are none); completeness = (Σ min(D_gt at predicted edges, 10) + Σ min(D_est at
    GT edges, 10)) / (#predicted + #GT edges). NaN for both if the GT has no edge.
    """
    edges_gt = np.asarray(edges_gt, bool)
    edges_est = np.asarray(edges_est, bool)
    if edges_gt.shape != edges_est.shape or edges_gt.ndim != 2:
        raise ValueError(f"edges_gt has shape {edges_gt.shape} but edges_est has shape {edges_est.shape}")
    if not edges_gt.any():
        return float("nan"), float("nan")
    d_gt = ndimage.distance_transform_edt(~edges_gt)
    d_est = ndimage.distance_transform_edt(~edges_est)
    near = edges_est & (d_gt < DBE_MAX_DIST)
    if not near.any():
        return DBE_MAX_DIST, DBE_MAX_DIST
    acc = np.sum(d_gt[near]) / np.sum(near)
    ch1 = np.minimum(d_gt * edges_est, DBE_MAX_DIST)
    ch2 = np.minimum(d_est * edges_gt, DBE_MAX_DIST)
    comp = (np.sum(ch1) + np.sum(ch2)) / (np.sum(edges_est) + np.sum(edges_gt))
    return float(acc), float(comp)


def depth_boundary_error(edges_gt: np.ndarray, pred: np.ndarray) -> tuple[float, float]:
    """Depth boundary error ε_DBE (accuracy, completeness) of a prediction, as iBims-1 v0.9.

    Args:
      edges_gt: (H, W) bool ground-truth boundaries (iBims-1's edge maps, or
        :func:`edges_from_depth` of the GT depth).
      pred: (H, W) predicted depth at GT resolution, 0 = invalid.

    The prediction is normalised to [0, 1] (zeros ignored), its edges found with Canny
    (:func:`edges_from_depth`), and the distances computed by :func:`boundary_error_from_edges`.
    Returns (NaN, NaN) when the GT has no edge. Lower is better for both.
    """
    edges_gt = np.asarray(edges_gt, bool)
    pred = np.asarray(pred)
    if edges_gt.shape != pred.shape or pred.ndim != 2:
        raise ValueError(f"edges_gt has shape {edges_gt.shape} but pred has shape {pred.shape}; need equal (H, W)")
    if not edges_gt.any():
        return float("nan"), float("nan")
    return boundary_error_from_edges(edges_gt, edges_from_depth(pred))


# ---------------------------------------------------------------------------------- printing


def _fmt(v) -> str:
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(v)
    try:
        return f"{float(v):.4f}"
    except (TypeError, ValueError):
        return str(v)


def format_table(results: Mapping) -> str:
    """Plain-text table of metrics.

    ``results`` is either one row ``{metric: value}`` or several ``{row_name: {metric: value}}``.
    Known metrics come first in the usual order (abs_diff … a3, dbe_acc, dbe_comp), others after;
    values are printed with 4 decimals, a missing metric as "-".
    """
    if not results:
        return "(no results)"
    nested = all(isinstance(v, Mapping) for v in results.values())
    rows = dict(results) if nested else {"": dict(results)}
    known = METRIC_NAMES + DBE_NAMES
    seen = [k for r in rows.values() for k in r]
    columns = [k for k in known if k in seen] + sorted(set(seen) - set(known), key=seen.index)
    header = ([""] if nested else []) + list(columns)
    body = [
        ([str(name)] if nested else []) + [_fmt(r[c]) if c in r else "-" for c in columns]
        for name, r in rows.items()
    ]
    widths = [max(len(line[i]) for line in [header] + body) for i in range(len(header))]
    lines = ["  ".join(cell.rjust(width) for cell, width in zip(line, widths)) for line in [header] + body]
    return "\n".join(lines)
