"""View reconstruction (paper eq. 5) and the SC-DepthV3 photo-and-geometry loss, NHWC.

Behaviour follows SC-Depth (``sc_depth_pl``, pinned by ``golden/losses_sc_depth.npz``):

- per pixel ``0.15·|I − I'| + 0.85·clip((1 − SSIM)/2, 0, 1)``, averaged over colour channels;
- valid pixels: the warped and the target colour (channel mean of |·|) exceed 1e-3, which drops
  samples that read the zero padding outside the reference image;
- auto-mask: keep pixels where the warp beats the identity (unwarped reference) in L1 colour;
- dynamic weighting: the photometric map is multiplied by ``1 − diff_depth`` (gradient stopped),
  which down-weights pixels whose geometry disagrees (moving objects, occlusions);
- both directions (target→reference and reference→target) for every reference, then the
  per-pixel minimum over all of them, selected by the L1 colour error.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp

from borejax.geometry import Sampling, inverse_warp
from borejax.losses._util import box_mean, check_nhwc, check_same_shape, mean_on_mask
from borejax.losses.geometry import depth_inconsistency
from borejax.models.layers import reflect_pad

Array = jnp.ndarray

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
SSIM_WINDOW = 7
# Weight of the SSIM term in the photometric map (the paper's λ); L1 gets 1 − λ.
SSIM_WEIGHT = 0.85
# A pixel whose channel-mean absolute colour is at or below this is treated as "no data".
VALID_COLOR_EPS = 1e-3


def ssim(x: Array, y: Array) -> Array:
    """Per-pixel SSIM dissimilarity ``clip((1 − SSIM(x, y))/2, 0, 1)``, shape of the inputs (NHWC).

    Local statistics are 7x7 means (stride 1) over reflection padding of 3, so the output has the
    input's size; C1 = 0.01², C2 = 0.03² (inputs in [0, 1]). Computed per channel.
    """
    check_nhwc("x", x)
    check_same_shape("x", x, "y", y)
    pad = SSIM_WINDOW // 2
    if x.shape[1] <= pad or x.shape[2] <= pad:
        raise ValueError(f"ssim needs H and W > {pad} for reflection padding, got shape {tuple(x.shape)}")
    xp = reflect_pad(x, pad)
    yp = reflect_pad(y, pad)
    mu_x = box_mean(xp, SSIM_WINDOW)
    mu_y = box_mean(yp, SSIM_WINDOW)
    sigma_x = box_mean(xp * xp, SSIM_WINDOW) - mu_x**2
    sigma_y = box_mean(yp * yp, SSIM_WINDOW) - mu_y**2
    sigma_xy = box_mean(xp * yp, SSIM_WINDOW) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return jnp.clip((1 - num / den) / 2, 0.0, 1.0)


def pairwise_loss(
    tgt_img: Array,
    ref_img: Array,
    tgt_depth: Array,
    ref_depth: Array,
    pose: Array,
    K: Array,
    *,
    use_ssim: bool = True,
    auto_mask: bool = True,
    dynamic_weight: bool = True,
    sampling: Sampling = "lineage",
) -> tuple[Array, Array, Array, Array]:
    """Photometric and geometric error of reconstructing the target view from one reference.

    Args:
      tgt_img, ref_img: (B, H, W, 3) images in [0, 1].
      tgt_depth, ref_depth: (B, H, W, 1) depths.
      pose: (B, 6) target→reference pose; K: (B, 3, 3).
      use_ssim: add the SSIM term (else L1 only). auto_mask: keep only pixels where the warp beats
        the identity. dynamic_weight: multiply the photometric map by ``1 − diff_depth``.
      sampling: see :func:`borejax.geometry.inverse_warp`.

    Returns:
      ``(diff_img, diff_color, diff_depth, valid_mask)``, each (B, H, W, 1): the photometric map,
      the channel-mean L1 colour error (used to pick the best view), the depth inconsistency and
      the {0, 1} float mask of pixels to use.
    """
    check_nhwc("tgt_img", tgt_img)
    check_same_shape("tgt_img", tgt_img, "ref_img", ref_img)
    check_same_shape("tgt_depth", tgt_depth, "ref_depth", ref_depth)
    check_same_shape("tgt_depth", tgt_depth, "tgt_img[..., :1]", tgt_img[..., :1])

    warped, projected_depth, computed_depth, _ = inverse_warp(
        ref_img, tgt_depth, ref_depth, pose, K, sampling=sampling
    )
    diff_depth = depth_inconsistency(computed_depth, projected_depth)

    valid_ref = jnp.mean(jnp.abs(warped), axis=-1, keepdims=True) > VALID_COLOR_EPS
    valid_tgt = jnp.mean(jnp.abs(tgt_img), axis=-1, keepdims=True) > VALID_COLOR_EPS
    valid = valid_ref & valid_tgt

    abs_diff = jnp.abs(tgt_img - warped)
    diff_color = jnp.mean(abs_diff, axis=-1, keepdims=True)
    if auto_mask:
        identity_err = jnp.mean(jnp.abs(tgt_img - ref_img), axis=-1, keepdims=True)
        valid = valid & (diff_color < identity_err)

    diff_img = jnp.clip(abs_diff, 0.0, 1.0)
    if use_ssim:
        diff_img = (1 - SSIM_WEIGHT) * diff_img + SSIM_WEIGHT * ssim(tgt_img, warped)
    diff_img = jnp.mean(diff_img, axis=-1, keepdims=True)
    if dynamic_weight:
        diff_img = diff_img * jax.lax.stop_gradient(1 - diff_depth)
    return diff_img, diff_color, diff_depth, valid.astype(diff_img.dtype)


def _as_list(x, name: str, single_ndim: int) -> list:
    """Accept a list/tuple of per-reference arrays, or one array stacked on axis 1 (B, R, ...)."""
    if isinstance(x, (list, tuple)):
        if len(x) == 0:
            raise ValueError(f"{name} is empty: need at least one reference frame")
        return list(x)
    if getattr(x, "ndim", None) == single_ndim + 1:
        return [x[:, r] for r in range(x.shape[1])]
    raise ValueError(
        f"{name} must be a list of arrays or one array stacked on axis 1 with {single_ndim + 1} dims, "
        f"got {type(x).__name__} with shape {getattr(x, 'shape', None)}"
    )


def photo_and_geometry_loss(
    tgt_img: Array,
    ref_imgs: Sequence[Array] | Array,
    tgt_depth: Array,
    ref_depths: Sequence[Array] | Array,
    poses: Sequence[Array] | Array,
    poses_inv: Sequence[Array] | Array,
    K: Array,
    *,
    use_ssim: bool = True,
    auto_mask: bool = True,
    dynamic_weight: bool = True,
    min_optimize: bool = True,
    min_pixels: float = 100.0,
    sampling: Sampling = "lineage",
) -> tuple[Array, Array, Array]:
    """SC-DepthV3's photometric loss L_view and geometric loss L_geo over all references.

    Every reference r contributes two pairwise maps: target→reference (``poses[r]``) and
    reference→target (``poses_inv[r]``, warping the target onto the reference). With
    ``min_optimize`` the map with the lowest L1 colour error is picked per pixel (the lineage's
    choice, not the photometric map itself) and its photometric, depth and mask values are used;
    otherwise all maps are averaged. Means are taken over the mask, 0 if it has <= ``min_pixels``
    pixels (lineage: 100; lower it for tiny test images).

    Args:
      ref_imgs, ref_depths, poses, poses_inv: lists with one entry per reference — (B, H, W, 3),
        (B, H, W, 1), (B, 6), (B, 6) — or arrays stacked on axis 1 ((B, R, H, W, 3), ..., (B, R, 6)).

    Returns:
      ``(photo_loss, geometry_loss, dynamic_mask)``: two scalars and the (B, H, W, 1) weight
      ``mean_r(1 − diff_depth_r)`` of the target→reference passes, with diff_depth set to 0 where
      that pass's mask is 0 (so unusable pixels count as reliable). Its gradient is stopped; the
      mask-ranking loss uses it to find unreliable (dynamic or occluded) pixels.
    """
    ref_imgs = _as_list(ref_imgs, "ref_imgs", 4)
    ref_depths = _as_list(ref_depths, "ref_depths", 4)
    poses = _as_list(poses, "poses", 2)
    poses_inv = _as_list(poses_inv, "poses_inv", 2)
    counts = {len(ref_imgs), len(ref_depths), len(poses), len(poses_inv)}
    if len(counts) != 1:
        raise ValueError(
            f"ref_imgs, ref_depths, poses, poses_inv must have one entry per reference, got "
            f"{len(ref_imgs)}, {len(ref_depths)}, {len(poses)}, {len(poses_inv)}"
        )
    for r in range(len(ref_imgs)):
        check_same_shape("tgt_img", tgt_img, f"ref_imgs[{r}]", ref_imgs[r])
        check_same_shape("tgt_depth", tgt_depth, f"ref_depths[{r}]", ref_depths[r])
    # The 2R passes, in the lineage's order (t→r0, r0→t, t→r1, r1→t, ...), run as one vmapped
    # pass over a stacked leading axis: a quarter of the program to compile for two references.
    view = []  # (image, source image, depth, source depth, pose) per pass
    for ref_img, ref_depth, pose, pose_inv in zip(ref_imgs, ref_depths, poses, poses_inv):
        view.append((tgt_img, ref_img, tgt_depth, ref_depth, pose))
        view.append((ref_img, tgt_img, ref_depth, tgt_depth, pose_inv))
    stacked = [jnp.stack(parts) for parts in zip(*view)]
    pass_fn = functools.partial(
        pairwise_loss, use_ssim=use_ssim, auto_mask=auto_mask, dynamic_weight=dynamic_weight, sampling=sampling
    )
    per_pass = jax.vmap(lambda a, b, c, d, p: pass_fn(a, b, c, d, p, K))(*stacked)  # each (2R, B, H, W, 1)
    diff_img, diff_color, diff_depth, valid = (jnp.moveaxis(m[..., 0], 0, -1) for m in per_pass)

    if min_optimize:
        best = jnp.argmin(diff_color, axis=-1, keepdims=True)
        diff_img = jnp.take_along_axis(diff_img, best, axis=-1)
        diff_depth = jnp.take_along_axis(diff_depth, best, axis=-1)
        valid = jnp.take_along_axis(valid, best, axis=-1)

    photo = mean_on_mask(diff_img, valid, min_pixels)
    geometry = mean_on_mask(diff_depth, valid, min_pixels)

    # Dynamic mask from the target→reference passes (even indices) only, as the lineage.
    fwd_depth, fwd_valid = per_pass[2][0::2], per_pass[3][0::2]
    dynamic = jnp.mean(1 - jnp.where(fwd_valid < 1, 0.0, fwd_depth), axis=0)
    return photo, geometry, jax.lax.stop_gradient(dynamic)
