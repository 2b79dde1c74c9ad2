"""`LossWeights`: every weight and switch of the training loss, in one place.

A module of its own (no jax) so that `boundary.py` takes its θ, ϑ defaults from here and the
training configs (`configs/default.py`) build `c.loss` from these fields.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """The weights and switches of `total_loss` (hashable, so it can be a static jit argument).

    The paper's values are the defaults (α = β = γ = 1, θ = ϑ = 0.1, ε = 0.01). The photometric
    switches are SC-Depth's ``--no_*`` flags, inverted.
    """

    photo: float = 1.0  # α, L_view (eq. 5)
    geometry: float = 1.0  # β, L_geo (eq. 6)
    boundary: float = 1.0  # γ, L_bnd (eq. 7)
    theta: float = 0.1  # θ inside L_bnd: the surface-normal term
    vartheta: float = 0.1  # ϑ inside L_bnd: the Sobel-boundary term
    semantic: float = 0.01  # ε, L_sem against the frozen teacher (eq. 4); stage 2 only
    smooth: float = 0.0  # SC-DepthV3's edge-aware smoothness (0 = off)
    normal_l1: float = 0.0  # SC-DepthV3's normal L1 against the pseudo depth's normals (0 = off)
    mask_rank: float = 0.0  # SC-DepthV3's dynamic-region ranking loss (0 = off)
    normal_rank: float = 0.0  # SC-DepthV3's normal ranking loss (0 = off)
    use_ssim: bool = True  # L_view mixes 0.85·SSIM into the L1 (off: L1 only)
    auto_mask: bool = True  # keep pixels where the warp beats the identity
    dynamic_weight: bool = True  # weight pixels by 1 − diff_depth (dynamic regions)
    min_optimize: bool = True  # minimum over the references per pixel (off: their mean)
    min_valid_pixels: int = 100  # a masked mean over this many pixels or fewer is 0 (SC-Depth: 100)
    sampling: str = "lineage"  # warp convention: "lineage" (SC-Depth's) or "exact"
    normal_rank_max_anchors: int | None = None  # anchors per normal-ranking pass (None: one per edge pixel)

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
