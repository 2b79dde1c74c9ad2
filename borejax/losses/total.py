"""Stage-1 and stage-2 training objectives of BoRe-Depth (paper eq. 8–9), every weight from config.

stage 1: ``α·L_view + β·L_geo + γ·L_bnd`` (with L_bnd's own θ, ϑ);
stage 2: the same plus ``ε·L_sem`` against the frozen teacher's features.

The stage is given by the inputs: :func:`total_loss` adds L_sem when ``feats`` and
``teacher_feats`` are passed (stage 2) and leaves it out when they are not (stage 1), so one
:class:`LossWeights` serves both stages. SC-DepthV3's optional terms (smoothness, normal L1, mask
ranking, normal ranking) are off by default and switched on by a non-zero weight. They follow the
original, except that pixels with invalid (0) pseudo depth are left out (the original's pseudo
labels have none), which changes nothing for valid labels.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from borejax.losses.boundary import boundary_terms, boundary_valid_mask, depth_to_normals, normal_l1_loss
from borejax.losses.photometric import photo_and_geometry_loss
from borejax.losses.ranking import mask_ranking_loss, normal_ranking_loss
from borejax.losses.semantic import semantic_loss
from borejax.losses.smoothness import smooth_loss
from borejax.losses.weights import LossWeights

Array = jnp.ndarray

# The weighted terms, in the order they are summed (a fixed order keeps the float sum, and so
# the parity with the reference step, exact).
WEIGHTED_TERMS = ("photo", "geometry", "boundary", "semantic", "smooth", "normal_l1", "mask_rank", "normal_rank")
AUX_KEYS = (*WEIGHTED_TERMS[:3], "boundary_normal", "boundary_edge", *WEIGHTED_TERMS[3:], "total")

__all__ = ["AUX_KEYS", "LossWeights", "total_loss"]


def total_loss(
    tgt_img: Array,
    ref_imgs: Sequence[Array] | Array,
    tgt_depth: Array,
    ref_depths: Sequence[Array] | Array,
    poses: Sequence[Array] | Array,
    poses_inv: Sequence[Array] | Array,
    K: Array,
    *,
    pseudo_depth: Array | None = None,
    feats: Sequence[Array] | None = None,
    teacher_feats: Sequence[Array] | None = None,
    weights: LossWeights,
    rng: Array | None = None,
) -> tuple[Array, dict]:
    """The full training loss and its terms.

    Args:
      tgt_img: (B, H, W, 3) in [0, 1]; ref_imgs: list of (B, H, W, 3) (or (B, R, H, W, 3)).
      tgt_depth, ref_depths: predicted depths (B, H, W, 1) / list of them (or (B, R, H, W, 1)).
      poses, poses_inv: lists of (B, 6) target→reference and reference→target poses (or (B, R, 6)).
      K: (B, 3, 3) intrinsics at network resolution.
      pseudo_depth: (B, H, W, 1) teacher depth, any scale, 0 = invalid; needed by L_bnd and the
        SC-DepthV3 pseudo-label terms.
      feats, teacher_feats: the depth encoder's and the frozen teacher's 5 features (stage 2).
      weights: :class:`LossWeights`.
      rng: PRNG key, needed when a ranking loss has a non-zero weight.

    Returns:
      ``(loss, aux)``: the scalar loss and a dict of scalar terms (keys :data:`AUX_KEYS`, unweighted;
      0 for terms that are off), with ``aux["total"] = loss``.
    """
    w = weights
    _check_inputs(w, pseudo_depth, feats, teacher_feats, rng)
    terms = {}
    terms["photo"], terms["geometry"], dynamic_mask = photo_and_geometry_loss(
        tgt_img, ref_imgs, tgt_depth, ref_depths, poses, poses_inv, K, **w.photometric_options())
    if w.boundary != 0:
        terms["boundary_normal"], terms["boundary_edge"] = boundary_terms(tgt_depth, pseudo_depth, K)
        terms["boundary"] = w.theta * terms["boundary_normal"] + w.vartheta * terms["boundary_edge"]
    if feats is not None and w.semantic != 0:
        terms["semantic"] = semantic_loss(feats, teacher_feats)
    terms.update(_sc_depth_v3_terms(w, tgt_img, tgt_depth, pseudo_depth, dynamic_mask, K, rng))

    loss = w.photo * terms["photo"]
    for name in WEIGHTED_TERMS[1:]:
        if name in terms:
            loss = loss + getattr(w, name) * terms[name]
    zero = jnp.zeros((), tgt_depth.dtype)
    return loss, {**{k: zero for k in AUX_KEYS}, **terms, "total": loss}


def _check_inputs(w: LossWeights, pseudo_depth, feats, teacher_feats, rng) -> None:
    """The inputs the weights call for, checked before any computation."""
    if not isinstance(w, LossWeights):
        raise ValueError(f"weights must be a LossWeights, got {type(w).__name__}")
    needs_pseudo = {"boundary": w.boundary, "normal_l1": w.normal_l1, "mask_rank": w.mask_rank,
                    "normal_rank": w.normal_rank}  # fmt: skip
    if pseudo_depth is None and any(v != 0 for v in needs_pseudo.values()):
        on = [k for k, v in needs_pseudo.items() if v != 0]
        raise ValueError(f"pseudo_depth is required by the non-zero loss weight(s) {on}")
    if rng is None and (w.mask_rank != 0 or w.normal_rank != 0):
        raise ValueError("rng (a jax PRNG key) is required when mask_rank or normal_rank is non-zero")
    if (feats is None) != (teacher_feats is None):
        raise ValueError("stage 2 needs both feats and teacher_feats; got only one of them")


def _sc_depth_v3_terms(w: LossWeights, tgt_img, tgt_depth, pseudo_depth, dynamic_mask, K, rng) -> dict:
    """SC-DepthV3's optional terms, each present only when its weight is non-zero (unweighted)."""
    terms = {}
    if w.smooth != 0:
        terms["smooth"] = smooth_loss(tgt_depth, tgt_img)
    if w.normal_l1 != 0 or w.normal_rank != 0:
        pred_normal = depth_to_normals(tgt_depth, K)
        pseudo_normal = jax.lax.stop_gradient(depth_to_normals(pseudo_depth, K))
        if w.normal_l1 != 0:
            terms["normal_l1"] = normal_l1_loss(pred_normal, pseudo_normal, boundary_valid_mask(pseudo_depth))
    if w.mask_rank != 0 or w.normal_rank != 0:
        key_mask, key_normal = jax.random.split(rng)
        if w.mask_rank != 0:
            terms["mask_rank"] = mask_ranking_loss(tgt_depth, pseudo_depth, dynamic_mask, key_mask)
        if w.normal_rank != 0:
            terms["normal_rank"] = normal_ranking_loss(pseudo_depth, tgt_img, pred_normal, pseudo_normal, key_normal,
                                                       max_anchors=w.normal_rank_max_anchors)
    return terms
