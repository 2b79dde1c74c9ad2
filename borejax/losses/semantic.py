"""BoRe-Depth's semantic information loss (paper eq. 4)."""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from borejax.losses._util import safe_sqrt

Array = jnp.ndarray

COSINE_EPS = 1e-8


def cosine_map(a: Array, b: Array, eps: float = COSINE_EPS) -> Array:
    """Per-pixel cosine similarity over the channel axis (last) of two NHWC maps → (B, H, W).

    ``a·b / max(|a|·|b|, eps)``; a zero feature vector gives 0 (and finite gradients).
    """
    dot = jnp.sum(a * b, axis=-1)
    norm = safe_sqrt(jnp.sum(a * a, axis=-1)) * safe_sqrt(jnp.sum(b * b, axis=-1))
    return dot / jnp.maximum(norm, eps)


def semantic_loss(feats: Sequence[Array], teacher_feats: Sequence[Array]) -> Array:
    """L_sem = 1 − (1/N)·Σ_i mean_pixels cos(F_i, F_ss_i) over the N (= 5) encoder levels.

    Args:
      feats: the depth encoder's features, a list of NHWC arrays (levels may differ in size and
        channels).
      teacher_feats: the frozen semantic encoder's features, same shapes level by level; their
        gradient is stopped.

    Identical features give 0; the range is [0, 2].
    """
    feats = list(feats)
    teacher_feats = list(teacher_feats)
    if len(feats) != len(teacher_feats) or not feats:
        raise ValueError(
            f"feats has {len(feats)} levels but teacher_feats has {len(teacher_feats)}; "
            "they must match and be non-empty"
        )
    total = 0.0
    for i, (f, g) in enumerate(zip(feats, teacher_feats)):
        if f.ndim != 4 or tuple(f.shape) != tuple(g.shape):
            raise ValueError(
                f"level {i}: feats has shape {tuple(f.shape)} but teacher_feats has shape "
                f"{tuple(g.shape)}; each level must be NHWC and match"
            )
        total = total + jnp.mean(cosine_map(f, jax.lax.stop_gradient(g)))
    return 1.0 - total / len(feats)
