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

import dataclasses
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp

from borejax.losses.boundary import boundary_terms, boundary_valid_mask, depth_to_normals, normal_l1_loss
from borejax.losses.photometric import photo_and_geometry_loss
from borejax.losses.ranking import mask_ranking_loss, normal_ranking_loss
from borejax.losses.semantic import semantic_loss
from borejax.losses.smoothness import smooth_loss

Array = jnp.ndarray

AUX_KEYS = (
    "photo",
    "geometry",
    "boundary",
    "boundary_normal",
    "boundary_edge",
    "semantic",
    "smooth",
    "normal_l1",
    "mask_rank",
    "normal_rank",
    "total",
)


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Every weight and switch of the training loss (hashable, so it can be a static jit argument).

    Weights: ``photo`` α (L_view), ``geometry`` β (L_geo), ``boundary`` γ (L_bnd), ``theta`` θ and
    ``vartheta`` ϑ (inside L_bnd: normal and Sobel-boundary parts), ``semantic`` ε (L_sem, used in
    stage 2 only), and SC-DepthV3's optional ``smooth``, ``normal_l1``, ``mask_rank``,
    ``normal_rank``. Paper values are the defaults (α = β = γ = 1, θ = ϑ = 0.1, ε = 0.01).

    Switches of the photometric loss (SC-Depth's ``no_*`` flags, inverted): ``use_ssim``,
    ``auto_mask``, ``dynamic_weight``, ``min_optimize``; ``min_valid_pixels``: masked means with
    this many pixels or fewer are 0 (SC-Depth: 100); ``sampling``: warp convention
    ("lineage" = SC-Depth's, "exact"); ``normal_rank_max_anchors``: anchors per sampling pass
    of the normal ranking loss (None = one per edge pixel, as the original).
    """

    photo: float = 1.0
    geometry: float = 1.0
    boundary: float = 1.0
    theta: float = 0.1
    vartheta: float = 0.1
    semantic: float = 0.01
    smooth: float = 0.0
    normal_l1: float = 0.0
    mask_rank: float = 0.0
    normal_rank: float = 0.0
    use_ssim: bool = True
    auto_mask: bool = True
    dynamic_weight: bool = True
    min_optimize: bool = True
    min_valid_pixels: int = 100
    sampling: str = "lineage"
    normal_rank_max_anchors: int | None = None

    def __post_init__(self):
        if self.sampling not in ("lineage", "exact"):
            raise ValueError(f"LossWeights.sampling must be 'lineage' or 'exact', got {self.sampling!r}")

    def photometric_options(self) -> dict:
        """The photometric switches as `photo_and_geometry_loss` keyword arguments (the training
        loss and the photometric validation use the same ones)."""
        return {"use_ssim": self.use_ssim, "auto_mask": self.auto_mask, "dynamic_weight": self.dynamic_weight,
                "min_optimize": self.min_optimize, "min_pixels": self.min_valid_pixels, "sampling": self.sampling}

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "LossWeights":
        """Build from a dict / ConfigDict; an unknown key is a ValueError that names it."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown loss weight(s) {unknown}; known: {sorted(names)}")
        return cls(**dict(values))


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
    if not isinstance(w, LossWeights):
        raise ValueError(f"weights must be a LossWeights, got {type(w).__name__}")
    # Validate the inputs the weights call for before any computation.
    needs_pseudo = {"boundary": w.boundary, "normal_l1": w.normal_l1, "mask_rank": w.mask_rank,
                    "normal_rank": w.normal_rank}  # fmt: skip
    if pseudo_depth is None and any(v != 0 for v in needs_pseudo.values()):
        on = [k for k, v in needs_pseudo.items() if v != 0]
        raise ValueError(f"pseudo_depth is required by the non-zero loss weight(s) {on}")
    if rng is None and (w.mask_rank != 0 or w.normal_rank != 0):
        raise ValueError("rng (a jax PRNG key) is required when mask_rank or normal_rank is non-zero")
    if (feats is None) != (teacher_feats is None):
        raise ValueError("stage 2 needs both feats and teacher_feats; got only one of them")

    zero = jnp.zeros((), tgt_depth.dtype)
    aux = {k: zero for k in AUX_KEYS}

    photo, geometry, dynamic_mask = photo_and_geometry_loss(
        tgt_img, ref_imgs, tgt_depth, ref_depths, poses, poses_inv, K, **w.photometric_options())
    aux["photo"], aux["geometry"] = photo, geometry
    loss = w.photo * photo + w.geometry * geometry

    if w.boundary != 0:
        normal_term, edge_term = boundary_terms(tgt_depth, pseudo_depth, K)
        aux["boundary_normal"], aux["boundary_edge"] = normal_term, edge_term
        aux["boundary"] = w.theta * normal_term + w.vartheta * edge_term
        loss = loss + w.boundary * aux["boundary"]

    if feats is not None and w.semantic != 0:
        aux["semantic"] = semantic_loss(feats, teacher_feats)
        loss = loss + w.semantic * aux["semantic"]

    if w.smooth != 0:
        aux["smooth"] = smooth_loss(tgt_depth, tgt_img)
        loss = loss + w.smooth * aux["smooth"]

    if w.normal_l1 != 0 or w.normal_rank != 0:
        pred_normal = depth_to_normals(tgt_depth, K)
        pseudo_normal = jax.lax.stop_gradient(depth_to_normals(pseudo_depth, K))
        if w.normal_l1 != 0:
            aux["normal_l1"] = normal_l1_loss(pred_normal, pseudo_normal, boundary_valid_mask(pseudo_depth))
            loss = loss + w.normal_l1 * aux["normal_l1"]

    if w.mask_rank != 0 or w.normal_rank != 0:
        key_mask, key_normal = jax.random.split(rng)
        if w.mask_rank != 0:
            aux["mask_rank"] = mask_ranking_loss(tgt_depth, pseudo_depth, dynamic_mask, key_mask)
            loss = loss + w.mask_rank * aux["mask_rank"]
        if w.normal_rank != 0:
            aux["normal_rank"] = normal_ranking_loss(
                pseudo_depth, tgt_img, pred_normal, pseudo_normal, key_normal,
                max_anchors=w.normal_rank_max_anchors,
            )  # fmt: skip
            loss = loss + w.normal_rank * aux["normal_rank"]

    aux["total"] = loss
    return loss, aux
