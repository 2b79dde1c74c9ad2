"""Training losses of borejax: pure, jit-able, differentiable functions on NHWC arrays.

Layout: ``photometric`` (SSIM, view reconstruction, the photo-and-geometry loss), ``geometry``
(geometric consistency), ``boundary`` (normals, Sobel boundaries, L_bnd, normal L1),
``semantic`` (L_sem), ``smoothness`` and ``ranking`` (SC-DepthV3's optional terms) and ``total``
(:class:`LossWeights`, :func:`total_loss`).
"""

from borejax.losses.boundary import (
    boundary_loss,
    boundary_terms,
    boundary_valid_mask,
    depth_to_normals,
    masked_lower_median,
    normal_l1_loss,
    sobel_magnitude,
    spatial_gradient,
)
from borejax.losses.geometry import depth_inconsistency, geometry_consistency_loss
from borejax.losses.photometric import pairwise_loss, photo_and_geometry_loss, ssim
from borejax.losses.ranking import (
    mask_ranking_loss,
    mask_ranking_loss_from_draws,
    mask_ranking_loss_replay,
    normal_ranking_edge_maps,
    normal_ranking_loss,
    normal_ranking_loss_from_draws,
    normal_ranking_loss_replay,
    unreliable_mask,
)
from borejax.losses.semantic import cosine_map, semantic_loss
from borejax.losses.smoothness import smooth_loss
from borejax.losses.total import AUX_KEYS, LossWeights, total_loss
from borejax.losses._util import mean_on_mask

__all__ = [
    "AUX_KEYS",
    "LossWeights",
    "boundary_loss",
    "boundary_terms",
    "boundary_valid_mask",
    "cosine_map",
    "depth_inconsistency",
    "depth_to_normals",
    "geometry_consistency_loss",
    "mask_ranking_loss",
    "mask_ranking_loss_from_draws",
    "mask_ranking_loss_replay",
    "masked_lower_median",
    "mean_on_mask",
    "normal_l1_loss",
    "normal_ranking_edge_maps",
    "normal_ranking_loss",
    "normal_ranking_loss_from_draws",
    "normal_ranking_loss_replay",
    "pairwise_loss",
    "photo_and_geometry_loss",
    "semantic_loss",
    "smooth_loss",
    "sobel_magnitude",
    "spatial_gradient",
    "ssim",
    "total_loss",
    "unreliable_mask",
]
