"""Edge-aware smoothness (SC-DepthV3's optional term), NHWC."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from borejax.losses._util import check_nhwc, check_same_shape

Array = jnp.ndarray


def smooth_loss(depth: Array, img: Array) -> Array:
    """Edge-aware first-order smoothness of ``depth`` (B, H, W, 1), guided by ``img`` (B, H, W, 3).

    The map is first divided by its per-image spatial mean (+1e-7), so the loss does not depend
    on the depth scale; its absolute x and y differences are weighted by ``exp(−|∇I|)`` (image
    differences averaged over channels) and the two means are added. SC-DepthV3 applies this to
    the depth map itself (not the disparity), which is what this function does too.
    """
    check_nhwc("depth", depth, 1)
    check_nhwc("img", img)
    check_same_shape("depth", depth, "img[..., :1]", img[..., :1])
    img = jax.lax.stop_gradient(img)
    norm = depth / (jnp.mean(depth, axis=(1, 2), keepdims=True) + 1e-7)
    grad_x = jnp.abs(norm[:, :, :-1] - norm[:, :, 1:])
    grad_y = jnp.abs(norm[:, :-1] - norm[:, 1:])
    img_x = jnp.mean(jnp.abs(img[:, :, :-1] - img[:, :, 1:]), axis=-1, keepdims=True)
    img_y = jnp.mean(jnp.abs(img[:, :-1] - img[:, 1:]), axis=-1, keepdims=True)
    return jnp.mean(grad_x * jnp.exp(-img_x)) + jnp.mean(grad_y * jnp.exp(-img_y))
