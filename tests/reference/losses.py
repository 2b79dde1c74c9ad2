"""borejax's stage-2 training losses in plain PyTorch (NCHW): the reference for the train-step benchmark.

The same terms as :func:`borejax.losses.total_loss` with ``LossWeights()`` — SC-DepthV3's photo
and geometry loss (SSIM + L1, auto-mask, dynamic weighting, per-pixel minimum over views),
BoRe-Depth's boundary loss and its semantic loss — written as a PyTorch user would, with autograd
for the gradients. ``tests/test_torchref_losses.py`` checks it against the SC-Depth golden fixture
(``losses_sc_depth.npz``) and against borejax's values and ``jax.grad``.

Where borejax departs from the SC-Depth original, this follows borejax: the projection divides by
``max(z, 1e-3) + 1e-7`` (finite for points behind the camera), means over a mask of 100 pixels or
fewer are 0, and the boundary loss drops pixels with invalid (0) pseudo depth.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F

Tensor = torch.Tensor

# Loss weights of stage 2 (borejax.losses.LossWeights' defaults, the paper's values).
PHOTO_WEIGHT = 1.0  # α
GEOMETRY_WEIGHT = 1.0  # β
BOUNDARY_WEIGHT = 1.0  # γ
THETA = 0.1  # θ, normal part of L_bnd
VARTHETA = 0.1  # ϑ, Sobel-boundary part of L_bnd
SEMANTIC_WEIGHT = 0.01  # ε
MIN_VALID_PIXELS = 100  # SC-Depth: a masked mean over <= 100 pixels is 0

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
SSIM_WINDOW = 7
SSIM_WEIGHT = 0.85  # λ of 0.15·L1 + 0.85·SSIM
VALID_COLOR_EPS = 1e-3  # channel-mean |colour| at or below this is "no data" (zero padding)
Z_EPS = 1e-7
Z_MIN = 1e-3
COSINE_EPS = 1e-8

SOBEL_X = ((-1.0, 0.0, 1.0), (-2.0, 0.0, 2.0), (-1.0, 0.0, 1.0))
SOBEL_Y = ((-1.0, -2.0, -1.0), (0.0, 0.0, 0.0), (1.0, 2.0, 1.0))


# ------------------------------------------------------------------------------------ geometry


def euler2mat(angles: Tensor) -> Tensor:
    """(B, 3) Euler angles (rx, ry, rz) -> (B, 3, 3) rotations R = Rx·Ry·Rz."""
    x, y, z = angles.unbind(1)
    zeros, ones = torch.zeros_like(x), torch.ones_like(x)
    cx, sx, cy, sy, cz, sz = x.cos(), x.sin(), y.cos(), y.sin(), z.cos(), z.sin()
    rot_x = torch.stack([ones, zeros, zeros, zeros, cx, -sx, zeros, sx, cx], 1).view(-1, 3, 3)
    rot_y = torch.stack([cy, zeros, sy, zeros, ones, zeros, -sy, zeros, cy], 1).view(-1, 3, 3)
    rot_z = torch.stack([cz, -sz, zeros, sz, cz, zeros, zeros, zeros, ones], 1).view(-1, 3, 3)
    return rot_x @ rot_y @ rot_z


def pose_vec2mat(pose: Tensor) -> Tensor:
    """(B, 6) pose vectors (tx, ty, tz, rx, ry, rz) -> (B, 3, 4) matrices [R | t]."""
    return torch.cat([euler2mat(pose[:, 3:]), pose[:, :3, None]], dim=2)


def backproject(depth: Tensor, K: Tensor) -> Tensor:
    """(B, 1, H, W) depth -> (B, 3, H, W) camera points ((u − cx)/fx·z, (v − cy)/fy·z, z) (kornia's
    ``depth_to_3d``; u = column, v = row, integer pixel centres)."""
    _, _, h, w = depth.shape
    v, u = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype, device=depth.device),
        torch.arange(w, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    z = depth[:, 0]
    return torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], dim=1)


def inverse_warp(img: Tensor, depth: Tensor, ref_depth: Tensor, pose: Tensor, K: Tensor):
    """Warp a reference view onto the target image plane (SC-DepthV3's ``inverse_warp``).

    Args: ``img`` the reference image (B, C, H, W); ``depth`` the target depth (B, 1, H, W);
    ``ref_depth`` the reference depth (B, 1, H, W); ``pose`` (B, 6) target→reference; ``K`` (B, 3, 3).

    Returns ``(projected_img, projected_depth, computed_depth, valid_mask)``, the outputs of
    ``borejax.geometry.inverse_warp`` in its order: the reference image and depth bilinearly
    sampled at the projections (zeros outside), the z of the target points in the reference camera
    (B, 1, H, W), and a float mask, 1 where the point lies in front of the reference camera
    (z >= 1e-3) and its sample position is inside the image (the losses do not use it).
    """
    b, _, h, w = img.shape
    P = K @ pose_vec2mat(pose)
    cam = P[:, :, :3] @ backproject(depth, K).flatten(2) + P[:, :, 3:]  # (B, 3, HW)
    z = cam[:, 2:3]
    # The original divides by z + 1e-7; the floor keeps points behind the camera finite (borejax).
    uv = cam[:, :2] / (z.clamp(min=Z_MIN) + Z_EPS)
    # SC-Depth's quirk, kept for parity: normalised as for align_corners=True but sampled with
    # align_corners=False, so column u is read at u·W/(W−1) − ½ (about 2% of samples fall outside).
    grid = torch.stack([uv[:, 0] / (w - 1), uv[:, 1] / (h - 1)], dim=-1).view(b, h, w, 2)
    grid = (grid - 0.5) * 2
    # Image and depth in one sampling pass.
    sampled = F.grid_sample(
        torch.cat([img, ref_depth], dim=1), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    computed_depth = z.view(b, 1, h, w)
    size = grid.new_tensor([w, h])
    pix = ((grid + 1) * size - 1) / 2  # where grid_sample reads, in pixels
    in_bounds = ((pix >= 0) & (pix <= size - 1)).all(dim=-1)[:, None]
    valid = (in_bounds & (computed_depth >= Z_MIN)).to(img.dtype)
    return sampled[:, :-1], sampled[:, -1:], computed_depth, valid


# --------------------------------------------------------------------------------- photometric


def ssim(x: Tensor, y: Tensor) -> Tensor:
    """Per-pixel, per-channel clamp((1 − SSIM(x, y))/2, 0, 1): 7x7 means over reflection padding."""
    pad = SSIM_WINDOW // 2
    x = F.pad(x, (pad, pad, pad, pad), mode="reflect")
    y = F.pad(y, (pad, pad, pad, pad), mode="reflect")
    c = x.shape[1]
    # The five local means in one pooling call.
    means = F.avg_pool2d(torch.cat([x, y, x * x, y * y, x * y], dim=1), SSIM_WINDOW, stride=1)
    mu_x, mu_y, xx, yy, xy = means.split(c, dim=1)
    sigma_x = xx - mu_x**2
    sigma_y = yy - mu_y**2
    sigma_xy = xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def depth_inconsistency(computed_depth: Tensor, projected_depth: Tensor) -> Tensor:
    """|D_comp − D_proj| / (D_comp + D_proj), 0 where the sum is 0 (never for valid depths)."""
    num = (computed_depth - projected_depth).abs()
    den = computed_depth + projected_depth
    ok = den != 0
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(den))


def pairwise_loss(
    tgt_img: Tensor,
    ref_img: Tensor,
    tgt_depth: Tensor,
    ref_depth: Tensor,
    pose: Tensor,
    K: Tensor,
    *,
    use_ssim: bool = True,
    auto_mask: bool = True,
    dynamic_weight: bool = True,
):
    """Photometric and geometric error of rebuilding the target view from one reference.

    Returns ``(diff_img, diff_color, diff_depth, valid_mask)``, each (B, 1, H, W): the photometric
    map, the channel-mean L1 colour error (picks the best view), the depth inconsistency and the
    {0, 1} float mask of usable pixels.
    """
    warped, projected_depth, computed_depth, _ = inverse_warp(ref_img, tgt_depth, ref_depth, pose, K)
    diff_depth = depth_inconsistency(computed_depth, projected_depth)

    # Pixels that read the zero padding (or a black target) carry no information.
    valid = (warped.abs().mean(1, keepdim=True) > VALID_COLOR_EPS) & (
        tgt_img.abs().mean(1, keepdim=True) > VALID_COLOR_EPS
    )
    abs_diff = (tgt_img - warped).abs()
    diff_color = abs_diff.mean(1, keepdim=True)
    if auto_mask:  # keep pixels where the warp beats the unwarped reference
        valid = valid & (diff_color < (tgt_img - ref_img).abs().mean(1, keepdim=True))

    diff_img = abs_diff.clamp(0, 1)
    if use_ssim:
        diff_img = (1 - SSIM_WEIGHT) * diff_img + SSIM_WEIGHT * ssim(tgt_img, warped)
    diff_img = diff_img.mean(1, keepdim=True)
    if dynamic_weight:  # down-weight geometrically inconsistent pixels; a weight, not a target
        diff_img = diff_img * (1 - diff_depth).detach()
    return diff_img, diff_color, diff_depth, valid.to(diff_img.dtype)


def mean_on_mask(values: Tensor, mask: Tensor, min_pixels: float = MIN_VALID_PIXELS) -> Tensor:
    """Mean of ``values`` over ``mask``; 0 when the mask has ``min_pixels`` or fewer pixels."""
    mask = mask.expand_as(values).to(values.dtype)
    count = mask.sum()
    return torch.where(count > min_pixels, (values * mask).sum() / count.clamp(min=1), torch.zeros_like(count))


def photo_and_geometry_loss(
    tgt_img: Tensor,
    ref_imgs: Sequence[Tensor],
    tgt_depth: Tensor,
    ref_depths: Sequence[Tensor],
    poses: Sequence[Tensor],
    poses_inv: Sequence[Tensor],
    K: Tensor,
    *,
    min_pixels: float = MIN_VALID_PIXELS,
):
    """SC-DepthV3's L_view and L_geo over all references (hparams v3, min-optimize, all masks on).

    Each reference gives two passes, target→reference (``poses[r]``) and reference→target
    (``poses_inv[r]``); per pixel the pass with the lowest L1 colour error supplies the
    photometric, depth and mask values. Returns ``(photo, geometry, dynamic_mask)``: two scalars
    and the detached (B, 1, H, W) weight mean_r(1 − diff_depth_r) of the target→reference passes,
    with diff_depth taken as 0 where that pass's mask is 0.
    """
    n = len(ref_imgs)
    if not (n == len(ref_depths) == len(poses) == len(poses_inv)) or n == 0:
        raise ValueError("ref_imgs, ref_depths, poses and poses_inv need one entry per reference")
    b = tgt_img.shape[0]
    # The 2R passes in SC-Depth's order (t→r0, r0→t, t→r1, ...), run as one batch of 2R·B.
    img_a, img_b, depth_a, depth_b, pose = [], [], [], [], []
    for ref_img, ref_depth, p, p_inv in zip(ref_imgs, ref_depths, poses, poses_inv):
        img_a += [tgt_img, ref_img]
        img_b += [ref_img, tgt_img]
        depth_a += [tgt_depth, ref_depth]
        depth_b += [ref_depth, tgt_depth]
        pose += [p, p_inv]
    out = pairwise_loss(
        torch.cat(img_a), torch.cat(img_b), torch.cat(depth_a), torch.cat(depth_b), torch.cat(pose),
        K.repeat(2 * n, 1, 1),
    )
    diff_img, diff_color, diff_depth, valid = (m.view(2 * n, b, *m.shape[1:]) for m in out)

    # SC-Depth picks the view by its L1 colour error, not by the photometric map.
    best = diff_color.argmin(dim=0, keepdim=True)
    photo = mean_on_mask(diff_img.gather(0, best), valid.gather(0, best), min_pixels)
    geometry = mean_on_mask(diff_depth.gather(0, best), valid.gather(0, best), min_pixels)

    fwd_depth, fwd_valid = diff_depth[0::2], valid[0::2]
    dynamic = (1 - torch.where(fwd_valid < 1, torch.zeros_like(fwd_depth), fwd_depth)).mean(0)
    return photo, geometry, dynamic.detach()


# ------------------------------------------------------------------------------------ boundary


def _sobel_pair(x: Tensor, scale: float) -> tuple[Tensor, Tensor]:
    """Per-channel 3x3 Sobel (d/du, d/dv) · scale with replicate padding, (B, C, H, W) each."""
    b, c, h, w = x.shape
    weight = x.new_tensor([SOBEL_X, SOBEL_Y])[:, None] * scale  # (2, 1, 3, 3); conv2d correlates
    g = F.conv2d(F.pad(x.reshape(b * c, 1, h, w), (1, 1, 1, 1), mode="replicate"), weight)
    return g[:, 0].view(b, c, h, w), g[:, 1].view(b, c, h, w)


def depth_to_normals(depth: Tensor, K: Tensor) -> Tensor:
    """Unit normals (B, 3, H, W) of (B, 1, H, W) depth, as kornia's ``depth_to_normals``:
    (∂X/∂u) × (∂X/∂v) of the back-projected points with normalised (/8) Sobel derivatives."""
    du, dv = _sobel_pair(backproject(depth, K), 1 / 8)
    return F.normalize(torch.linalg.cross(du, dv, dim=1), dim=1, eps=1e-12)


def _safe_sqrt(x: Tensor) -> Tensor:
    # sqrt whose gradient at 0 is 0, not inf (flat depth would otherwise give NaN gradients).
    pos = x > 0
    return torch.where(pos, torch.where(pos, x, torch.ones_like(x)).sqrt(), torch.zeros_like(x))


def sobel_magnitude(x: Tensor) -> Tensor:
    """sqrt(gx² + gy²) of the unnormalised 3x3 Sobel responses (replicate padding)."""
    gx, gy = _sobel_pair(x, 1.0)
    return _safe_sqrt(gx * gx + gy * gy)


def masked_lower_median(x: Tensor, mask: Tensor) -> Tensor:
    """Per-image lower median of ``x`` (B, 1, H, W) over the bool ``mask``, (B, 1, 1, 1); 1 if empty.

    The gradient goes to one pixel holding the median, the first in raster order (as borejax;
    nanmedian's index among equal values is unspecified).
    """
    b = x.shape[0]
    flat = x.flatten(1).masked_fill(~mask.flatten(1), math.nan)
    med = torch.nanmedian(flat.detach(), dim=1).values  # lower median of the non-NaN values
    first = (flat.detach() == med[:, None]).to(torch.uint8).argmax(dim=1, keepdim=True)
    med = flat.gather(1, first)
    count = mask.flatten(1).sum(1, keepdim=True)
    return torch.where(count > 0, med, torch.ones_like(med)).view(b, 1, 1, 1)


def boundary_valid_mask(pseudo_depth: Tensor) -> Tensor:
    """Pixels whose whole 3x3 neighbourhood has pseudo depth > 0 (bool, (B, 1, H, W)).

    A 3x3 min-pool; max_pool2d's padding ignores outside cells, the same as edge replication.
    """
    return -F.max_pool2d(-(pseudo_depth > 0).to(pseudo_depth.dtype), 3, stride=1, padding=1) > 0


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    mask = mask.expand_as(values).to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp(min=1)


def boundary_terms(depth: Tensor, pseudo_depth: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """BoRe-Depth's L_bnd parts before θ, ϑ: (mean |n(D) − n(PD)|, mean |∂(D/med D) − ∂(PD/med PD)|).

    ``pseudo_depth`` (B, 1, H, W) is the teacher's depth at any scale per image, 0 = invalid; means
    are over pixels with a fully valid 3x3 neighbourhood, medians over the valid pixels.
    """
    pseudo_depth = pseudo_depth.detach()
    pixel_valid = pseudo_depth > 0
    valid = boundary_valid_mask(pseudo_depth)
    b = depth.shape[0]

    normals = depth_to_normals(torch.cat([depth, pseudo_depth]), K.repeat(2, 1, 1))
    normal_term = _masked_mean((normals[:b] - normals[b:]).abs().mean(1, keepdim=True), valid)

    # Dividing by the median removes the pseudo depth's unknown scale.
    depth_n = depth / masked_lower_median(depth, pixel_valid)
    pseudo_n = pseudo_depth / masked_lower_median(pseudo_depth, pixel_valid)
    edges = sobel_magnitude(torch.cat([depth_n, pseudo_n]))
    edge_term = _masked_mean((edges[:b] - edges[b:]).abs(), valid)
    return normal_term, edge_term


# ------------------------------------------------------------------------------------ semantic


def semantic_loss(feats: Sequence[Tensor], teacher_feats: Sequence[Tensor]) -> Tensor:
    """L_sem = 1 − mean over levels of the pixel-mean cosine similarity of NCHW features (the
    teacher's detached). Written as f·g / max(|f|·|g|, 1e-8), borejax's form: F.cosine_similarity
    clamps each norm separately, which differs for near-zero feature vectors."""
    if len(feats) != len(teacher_feats) or not feats:
        raise ValueError(f"feats has {len(feats)} levels, teacher_feats {len(teacher_feats)}; need equal, > 0")
    total = 0.0
    for f, g in zip(feats, teacher_feats):
        g = g.detach()
        norm = torch.linalg.vector_norm(f, dim=1) * torch.linalg.vector_norm(g, dim=1)
        total = total + ((f * g).sum(1) / norm.clamp(min=COSINE_EPS)).mean()
    return 1.0 - total / len(feats)


# --------------------------------------------------------------------------------------- total


def total_loss(
    tgt_img: Tensor,
    ref_imgs: Sequence[Tensor],
    tgt_depth: Tensor,
    ref_depths: Sequence[Tensor],
    poses: Sequence[Tensor],
    poses_inv: Sequence[Tensor],
    K: Tensor,
    pseudo_depth: Tensor,
    feats: Sequence[Tensor] | None = None,
    teacher_feats: Sequence[Tensor] | None = None,
):
    """α·L_view + β·L_geo + γ·(θ·normal + ϑ·edge) [+ ε·L_sem when features are given].

    Returns ``(loss, terms)`` with unweighted scalar terms "photo", "geometry", "boundary"
    (θ·normal + ϑ·edge) and "semantic" (0 without features).
    """
    if (feats is None) != (teacher_feats is None):
        raise ValueError("the semantic loss needs both feats and teacher_feats")
    photo, geometry, _ = photo_and_geometry_loss(tgt_img, ref_imgs, tgt_depth, ref_depths, poses, poses_inv, K)
    normal_term, edge_term = boundary_terms(tgt_depth, pseudo_depth, K)
    boundary = THETA * normal_term + VARTHETA * edge_term
    loss = PHOTO_WEIGHT * photo + GEOMETRY_WEIGHT * geometry + BOUNDARY_WEIGHT * boundary
    semantic = torch.zeros_like(loss)
    if feats is not None:
        semantic = semantic_loss(feats, teacher_feats)
        loss = loss + SEMANTIC_WEIGHT * semantic
    return loss, {"photo": photo, "geometry": geometry, "boundary": boundary, "semantic": semantic}
