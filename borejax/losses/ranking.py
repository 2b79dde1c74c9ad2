"""SC-DepthV3's ranking losses, jit-able: edge-guided normal ranking and mask ranking.

Both losses sample pixel pairs at random. In the PyTorch original the number of samples depends
on the data (the number of edge pixels, the size of a random mask), which XLA cannot compile.
The formulation here keeps every array at a fixed size and turns the data-dependent counts into
masks and weights:

- A *draw* is the set of random numbers the original consumes (anchor indices, distances, a
  uniform field, a permutation). Each loss has a ``*_from_draws`` core that is a pure function of
  the inputs and such draws, padded to fixed sizes.
- The keyed entry points (:func:`normal_ranking_loss`, :func:`mask_ranking_loss`) make the draws
  with ``jax.random`` from a PRNG key, with the same distributions as the original, and call the
  core under jit.
- The replay entry points (:func:`normal_ranking_loss_replay`, :func:`mask_ranking_loss_replay`)
  take draws recorded from the original (variable-length arrays), pad them, and call the same
  core. This reproduces the golden fixture exactly, which checks the core.

All inputs are NHWC; only the predicted depth / normals receive gradients.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from borejax.losses._util import (
    SOBEL_X,
    SOBEL_Y_UP,
    check_nhwc,
    check_same_shape,
    correlate3x3,
    max_pool3x3_zeros,
    min_pool3x3,
    safe_sqrt,
)

Array = jnp.ndarray

EDGE_FRACTION = 0.1  # a pixel is an edge if its magnitude is >= 10% of the image's maximum
DIST_MIN, DIST_MAX = 3, 20  # pair distances are drawn from [3, 20)
BORDER = 5  # normal edges closer than this to the image border are ignored
UNRELIABLE_FRACTION = 0.2  # mask ranking: the 20% lowest dynamic-mask weights are "unreliable"
GLOBAL_SAMPLE_RATIO = 0.1  # mask ranking: share of pixels in the global random pairs
RANK_THETA = 0.15  # depth ratios above 1 + θ define an ordinal relation
FILTER_DEPTH = 1e-8


def _high_precision():
    """float64 when jax x64 is enabled (the original's ranking computes in double), else float32."""
    return jax.dtypes.canonicalize_dtype(jnp.float64)


# --------------------------------------------------------------------------- normal ranking


def _sobel_valid(x: Array) -> tuple[Array, Array]:
    """Unnormalised Sobel (x right, y up) on VALID windows, zero-padded back to full size."""
    pad = ((0, 0), (1, 1), (1, 1), (0, 0))
    gx = jnp.pad(correlate3x3(x, SOBEL_X), pad)
    gy = jnp.pad(correlate3x3(x, SOBEL_Y_UP), pad)
    return gx, gy


def image_edges(x: Array) -> tuple[Array, Array]:
    """Edge magnitude and angle (B, H, W, 1) of channel 0 of ``x`` (zero on the 1-pixel border)."""
    gx, gy = _sobel_valid(x[..., :1])
    # On the zero-padded border atan2(0, 0) = 0, as the original pads its angles with zeros.
    return safe_sqrt(gx * gx + gy * gy), jnp.arctan2(gy, gx)


def normal_edges(normals: Array) -> tuple[Array, Array]:
    """Edge magnitude and angle (B, H, W, 1) from the channel-mean absolute Sobel of a normal map."""
    gx, gy = _sobel_valid(normals)
    gx = jnp.mean(jnp.abs(gx), axis=-1, keepdims=True)
    gy = jnp.mean(jnp.abs(gy), axis=-1, keepdims=True)
    return safe_sqrt(gx * gx + gy * gy), jnp.arctan2(gy, gx)


def normal_ranking_edge_maps(pseudo_depth: Array, img: Array, pseudo_normal: Array) -> dict:
    """The edge maps the normal ranking loss samples from, before and after masking.

    Returns a dict of (B, H, W, 1) arrays: ``edges_img``, ``thetas_img`` (from image channel 0),
    ``edges_normal``, ``thetas_normal`` (from the pseudo normals), ``edges_depth`` (pseudo depth),
    all unmasked, plus ``edges_img_masked`` and ``edges_normal_masked``: both with the (dilated)
    pseudo-depth edges removed — so anchors lie on texture or normal creases, not on depth
    discontinuities — and the normal edges also without a 5-pixel border.
    """
    edges_img, thetas_img = image_edges(img)
    edges_normal, thetas_normal = normal_edges(pseudo_normal)
    edges_depth, _ = image_edges(pseudo_depth)
    h, w = img.shape[1:3]
    interior = jnp.zeros((1, h, w, 1), bool).at[:, BORDER:-BORDER, BORDER:-BORDER].set(True)
    depth_edge = edges_depth >= jnp.max(edges_depth) * EDGE_FRACTION  # max over the whole batch
    dilated = max_pool3x3_zeros(depth_edge.astype(edges_depth.dtype)) > 0
    return {
        "edges_img": edges_img,
        "thetas_img": thetas_img,
        "edges_normal": edges_normal,
        "thetas_normal": thetas_normal,
        "edges_depth": edges_depth,
        "edges_img_masked": jnp.where(dilated, 0.0, edges_img),
        "edges_normal_masked": jnp.where(dilated | ~interior, 0.0, edges_normal),
    }


def _edge_masks(edges: Array) -> Array:
    """(B, H, W, 1) magnitudes → (B, HW) bool: >= EDGE_FRACTION of each image's maximum."""
    flat = edges.reshape(edges.shape[0], -1).astype(_high_precision())
    return flat >= jnp.max(flat, axis=1, keepdims=True) * EDGE_FRACTION


def _rank_to_index(mask: Array, rank: Array) -> Array:
    """For each row of ``mask`` (B, N), the flat index of its rank-th True element (rank (B, S))."""
    csum = jnp.cumsum(mask.astype(jnp.int32), axis=1)
    return jax.vmap(lambda c, r: jnp.searchsorted(c, r + 1, side="left"))(csum, rank).astype(jnp.int32)


def _pair_indices(mask: Array, thetas: Array, rank: Array, dists: Array, h: int, w: int):
    """Edge-guided sampling: 4 points per anchor along the edge normal, paired a-b, b-c, c-d.

    mask (B, HW) edge pixels; thetas (B, HW); rank (B, S) anchor ranks in the edge list;
    dists (B, 4, S) distances in [3, 20) — the first two are taken backwards. Returns flat
    indices (B, 3, S) of the A and B ends of the 3·S pairs.
    """
    anchor = _rank_to_index(mask, rank)
    theta = jnp.take_along_axis(thetas, anchor, axis=1).astype(_high_precision())
    sign = jnp.array([-1, -1, 1, 1], _high_precision())[None, :, None]
    d = dists.astype(_high_precision()) * sign
    row0 = (anchor // w)[:, None, :]
    col0 = (anchor % w)[:, None, :]
    col = jnp.clip(col0 + jnp.round(d * jnp.abs(jnp.cos(theta))[:, None, :]).astype(jnp.int32), 0, w - 1)
    row = jnp.clip(row0 + jnp.round(d * jnp.abs(jnp.sin(theta))[:, None, :]).astype(jnp.int32), 0, h - 1)
    idx = row * w + col
    return idx[:, :3], idx[:, 1:]


def normal_ranking_loss_from_draws(
    pseudo_depth: Array,
    img: Array,
    pred_normal: Array,
    pseudo_normal: Array,
    ranks: Array,
    dists: Array,
    num_valid: Array | None = None,
) -> Array:
    """Core of the edge-guided normal ranking loss, given the random draws (fixed sizes).

    Two sampling passes per image: anchors on image edges (pass 0) and on pseudo-normal edges
    (pass 1). For each anchor, 4 points are placed along the edge's gradient direction and the
    pairs (a, b), (b, c), (c, d) are compared: the loss of a pair is
    ``| |n̂_A·n̂_B| − |n_A·n_B| |`` (pseudo vs predicted normals).

    Args:
      pseudo_depth (B, H, W, 1), img (B, H, W, 3), pred_normal / pseudo_normal (B, H, W, 3).
      ranks: (B, 2, S) int, anchor ranks into each pass's edge-pixel list (raster order); must be
        in [0, n_edges).
      dists: (B, 2, 4, S) int distances in [3, 20).
      num_valid: (B, 2) number of leading samples to use per pass; None = min(n_edges, S).

    Pairs with an end whose pseudo normal touches invalid pseudo depth (0) are left out.

    The original uses exactly n_edges anchors per pass and averages all pairs together. Here each
    pass's pairs are averaged over its ``m = num_valid`` anchors (3·m pairs) and the passes are
    combined with weights n_edges: loss = Σ n_p·mean_p / Σ n_p. When m = n_edges for every pass (the keyed loss
    with the default ``max_anchors=None``, and every replay) this equals the original's mean over
    all pairs; with fewer anchors it is an estimate of it with the same expectation per pass.
    """
    b, h, w, _ = img.shape
    hp = _high_precision()
    maps = normal_ranking_edge_maps(pseudo_depth, img, pseudo_normal)
    masks = jnp.stack([_edge_masks(maps["edges_img_masked"]), _edge_masks(maps["edges_normal_masked"])], 1)
    thetas = jnp.stack([maps["thetas_img"].reshape(b, -1), maps["thetas_normal"].reshape(b, -1)], 1)
    n_edges = jnp.sum(masks, axis=2)  # (B, 2)
    s = ranks.shape[-1]
    if num_valid is None:
        num_valid = jnp.minimum(n_edges, s)

    pred = pred_normal.reshape(b, h * w, -1).astype(hp)
    target = jax.lax.stop_gradient(pseudo_normal).reshape(b, h * w, -1).astype(hp)

    def gather(x, idx):  # x (B, HW, 3), idx (B, 3, S) → (B, 3, S, 3)
        out = jnp.take_along_axis(x, idx.reshape(b, -1, 1), axis=1)
        return out.reshape(b, 3, s, x.shape[-1])

    # Pairs touching a pseudo normal that depends on invalid pseudo depth (0 within the 3x3
    # stencil) are skipped; the original computes such a "consistency mask" but never applies it
    # (its pseudo depth has no invalid pixels, and then nothing is skipped).
    valid_px = min_pool3x3((jax.lax.stop_gradient(pseudo_depth) > 0).astype(img.dtype)) > 0
    valid_px = valid_px.reshape(b, h * w)

    weighted, weights = 0.0, 0.0
    for p in range(2):
        ia, ib = _pair_indices(masks[:, p], thetas[:, p], ranks[:, p], dists[:, p], h, w)
        target_cos = jnp.abs(jnp.sum(gather(target, ia) * gather(target, ib), axis=-1))
        input_cos = jnp.abs(jnp.sum(gather(pred, ia) * gather(pred, ib), axis=-1))
        use = jnp.arange(s)[None, None, :] < num_valid[:, p, None, None]
        use = use & jnp.take_along_axis(valid_px, ia.reshape(b, -1), 1).reshape(ia.shape)
        use = use & jnp.take_along_axis(valid_px, ib.reshape(b, -1), 1).reshape(ib.shape)
        pair_sum = jnp.sum(jnp.where(use, jnp.abs(target_cos - input_cos), 0.0), axis=(1, 2))
        count = jnp.sum(use, axis=(1, 2)).astype(hp)  # 3·m when every pair is valid
        n = jnp.where(count > 0, n_edges[:, p], 0).astype(hp)
        weighted = weighted + jnp.sum(n * pair_sum / jnp.maximum(count, 1.0))
        weights = weights + jnp.sum(n)
    return weighted / jnp.maximum(weights, 1.0)


def _edge_counts(pseudo_depth: Array, img: Array, pseudo_normal: Array) -> Array:
    """(B, 2) numbers of anchor candidates (edge pixels) of the two sampling passes."""
    maps = normal_ranking_edge_maps(pseudo_depth, img, pseudo_normal)
    return jnp.stack(
        [jnp.sum(_edge_masks(maps["edges_img_masked"]), 1), jnp.sum(_edge_masks(maps["edges_normal_masked"]), 1)],
        axis=1,
    )


def normal_ranking_loss(
    pseudo_depth: Array,
    img: Array,
    pred_normal: Array,
    pseudo_normal: Array,
    key: Array,
    *,
    max_anchors: int | None = None,
) -> Array:
    """Edge-guided normal ranking loss with its random sampling driven by ``key`` (jit-able).

    ``max_anchors=None`` draws, like the original, one anchor per edge pixel (arrays are padded
    to H·W, only the first n_edges are used), so the loss has the original's distribution.
    An integer S caps the anchors per pass at S (cheaper; see
    :func:`normal_ranking_loss_from_draws` for how the passes are then weighted).
    """
    check_nhwc("img", img)
    check_same_shape("pred_normal", pred_normal, "pseudo_normal", pseudo_normal)
    check_same_shape("pseudo_depth", pseudo_depth, "img[..., :1]", img[..., :1])
    b, h, w, _ = img.shape
    s = h * w if max_anchors is None else int(min(max_anchors, h * w))
    n_edges = _edge_counts(pseudo_depth, img, pseudo_normal)
    k_rank, k_dist = jax.random.split(key)
    ranks = jax.random.randint(k_rank, (b, 2, s), 0, jnp.maximum(n_edges, 1)[..., None])
    dists = jax.random.randint(k_dist, (b, 2, 4, s), DIST_MIN, DIST_MAX)
    return normal_ranking_loss_from_draws(pseudo_depth, img, pred_normal, pseudo_normal, ranks, dists)


def normal_ranking_loss_replay(
    pseudo_depth: Array,
    img: Array,
    pred_normal: Array,
    pseudo_normal: Array,
    draws: Sequence[Sequence[np.ndarray]],
) -> Array:
    """The normal ranking loss fed recorded draws instead of random ones (eager, not for jit).

    ``draws[b]`` = (image-edge anchor ranks (n0,), their distances (4, n0), normal-edge anchor
    ranks (n1,), their distances (4, n1)) for batch element b — the order in which the original
    consumes its random numbers. The draws must fit the data: n0 and n1 must equal the numbers
    of edge pixels, else ValueError. Enable jax x64 to compute in double like the original.
    """
    b, h, w, _ = img.shape
    if len(draws) != b:
        raise ValueError(f"draws has {len(draws)} entries but the batch has {b} images")
    n_edges = np.asarray(_edge_counts_jit(pseudo_depth, img, pseudo_normal))
    s = h * w
    ranks = np.zeros((b, 2, s), np.int32)
    dists = np.full((b, 2, 4, s), DIST_MIN, np.int32)
    for i, entry in enumerate(draws):
        if len(entry) != 4:
            raise ValueError(f"draws[{i}] must hold 4 arrays (ranks, dists, ranks, dists), got {len(entry)}")
        for p in range(2):
            r = np.asarray(entry[2 * p]).reshape(-1)
            d = np.asarray(entry[2 * p + 1])
            if r.shape[0] != n_edges[i, p] or d.shape != (4, r.shape[0]):
                raise ValueError(
                    f"draws[{i}] pass {p}: ranks {r.shape} and distances {d.shape} do not fit "
                    f"{n_edges[i, p]} edge pixels (expected ({n_edges[i, p]},) and (4, {n_edges[i, p]}))"
                )
            ranks[i, p, : r.shape[0]] = r
            dists[i, p, :, : r.shape[0]] = d
    return _normal_ranking_from_draws_jit(
        pseudo_depth, img, pred_normal, pseudo_normal, jnp.asarray(ranks), jnp.asarray(dists),
        jnp.asarray(n_edges),
    )


# The replay path runs eagerly (it checks the draws against the data); its array work is jitted.
_edge_counts_jit = jax.jit(_edge_counts)
_normal_ranking_from_draws_jit = jax.jit(normal_ranking_loss_from_draws)


# ----------------------------------------------------------------------------- mask ranking


def unreliable_mask(dynamic_mask: Array, fraction: float = UNRELIABLE_FRACTION) -> Array:
    """(B, H, W, 1) bool: per image, the int(fraction·H·W) pixels with the lowest dynamic weight.

    Ties are broken by raster order (stable sort).
    """
    check_nhwc("dynamic_mask", dynamic_mask, 1)
    b, h, w, _ = dynamic_mask.shape
    k = int(fraction * h * w)
    order = jnp.argsort(dynamic_mask.reshape(b, -1), axis=1, stable=True)
    flat = jnp.zeros((b, h * w), bool)
    flat = jax.vmap(lambda f, o: f.at[o[:k]].set(True))(flat, order)
    return flat.reshape(b, h, w, 1)


def _ordinal_target(za: Array, zb: Array, strict_first: bool) -> Array:
    """+1 where za/zb exceeds 1 + θ, −1 where zb/za does (the latter wins), else 0."""
    r1 = za / zb
    r2 = zb / za
    first = r1 > 1 + RANK_THETA if strict_first else r1 >= 1 + RANK_THETA
    target = jnp.where(first, 1.0, 0.0)
    return jnp.where(r2 > 1 + RANK_THETA, -1.0, target)


def _ranking_terms(pa: Array, pb: Array, target: Array, use: Array) -> tuple[Array, Array]:
    """Σ log(1 + exp(−t·(pa − pb))) over pairs with t ≠ 0 and ``use``, and their number."""
    keep = use & (target != 0)
    # softplus is log(1 + exp(x)) without overflow for large depth differences.
    terms = jax.nn.softplus(-target * (pa - pb))
    return jnp.sum(jnp.where(keep, terms, 0.0)), jnp.sum(keep)


def mask_ranking_loss_from_draws(
    pred_depth: Array,
    pseudo_depth: Array,
    dynamic_mask: Array,
    partners: Array,
    global_rand: Array,
    global_perm: Array,
) -> Array:
    """Core of the mask ranking loss, given its random draws (all fixed-size).

    Two sets of ordinal pairs, compared by the logistic ranking loss on predicted depth against
    the order of the pseudo depth (ratios beyond 1.15):

    - *percent-mask pairs*: each unreliable pixel (see :func:`unreliable_mask`) is paired with a
      reliable pixel of the same image; ``partners`` (B, k) indexes the image's reliable pixels
      in raster order (k = int(0.2·H·W), H·W − k reliable pixels).
    - *global pairs*: the pixels where ``global_rand`` (H, W) >= 0.9 (set A, the same for every
      image) are paired in raster order with those of A permuted by ``global_perm`` (H·W,);
      fixed size H·W with a validity mask.

    loss = (Σ terms of both sets) / (number of pairs with a non-zero target); 0 if there are none.
    Pairs with an end on invalid pseudo depth (<= 1e-8) are left out.
    """
    check_nhwc("pred_depth", pred_depth, 1)
    check_same_shape("pred_depth", pred_depth, "pseudo_depth", pseudo_depth)
    check_same_shape("pred_depth", pred_depth, "dynamic_mask", dynamic_mask)
    b, h, w, _ = pred_depth.shape
    n = h * w
    pred = pred_depth.reshape(b, n)
    gt = jax.lax.stop_gradient(pseudo_depth).reshape(b, n)

    k = int(UNRELIABLE_FRACTION * n)
    if partners.shape != (b, k):
        raise ValueError(f"partners must have shape ({b}, {k}), got {tuple(partners.shape)}")
    # The k lowest weights are the unreliable pixels (as unreliable_mask); sorting each part of
    # the order lists its pixels in raster order, as boolean indexing does in the original.
    order = jnp.argsort(jax.lax.stop_gradient(dynamic_mask).reshape(b, n), axis=1, stable=True)
    unrel_idx = jnp.sort(order[:, :k], axis=1)
    rel_idx = jnp.sort(order[:, k:], axis=1)
    partner_idx = jnp.take_along_axis(rel_idx, partners.astype(jnp.int32), axis=1)
    za = jnp.take_along_axis(gt, unrel_idx, axis=1)
    zb = jnp.take_along_axis(gt, partner_idx, axis=1)
    pa = jnp.take_along_axis(pred, unrel_idx, axis=1)
    pb = jnp.take_along_axis(pred, partner_idx, axis=1)
    # The original never sees invalid (0) pseudo depth here; such pairs would get an arbitrary order.
    valid1 = (za > FILTER_DEPTH) & (zb > FILTER_DEPTH)
    sum1, cnt1 = _ranking_terms(pa, pb, _ordinal_target(za, zb, strict_first=False), valid1)

    if global_rand.shape not in ((h, w), (1, h, w)) or global_perm.shape != (n,):
        raise ValueError(
            f"global_rand must be ({h}, {w}) and global_perm ({n},), got {tuple(global_rand.shape)} "
            f"and {tuple(global_perm.shape)}"
        )
    mask_a = global_rand.reshape(n) >= 1 - GLOBAL_SAMPLE_RATIO
    mask_b = mask_a[global_perm]
    count = jnp.sum(mask_a)
    # Selected pixels first, in raster order (stable sort of "not selected"); the rest is padding.
    idx_a = jnp.argsort(~mask_a, stable=True)
    idx_b = jnp.argsort(~mask_b, stable=True)
    za = gt[:, idx_a]
    zb = gt[:, idx_b]
    # Both ends must be valid (the original keeps a pair if either is, which only differs when
    # the pseudo depth has zeros; it has none in the lineage).
    use = (jnp.arange(n) < count)[None, :] & (za > FILTER_DEPTH) & (zb > FILTER_DEPTH)
    sum2, cnt2 = _ranking_terms(pred[:, idx_a], pred[:, idx_b], _ordinal_target(za, zb, strict_first=True), use)

    total = (cnt1 + cnt2).astype(pred.dtype)
    return (sum1 + sum2) / jnp.maximum(total, 1.0)


def mask_ranking_loss(pred_depth: Array, pseudo_depth: Array, dynamic_mask: Array, key: Array) -> Array:
    """Mask ranking loss with its random draws made from ``key`` (jit-able, fixed sizes).

    The draws have the original's distributions: uniform reliable partners, a uniform field
    thresholded at 0.9 and a uniform permutation.
    """
    check_nhwc("pred_depth", pred_depth, 1)
    b, h, w, _ = pred_depth.shape
    n = h * w
    k = int(UNRELIABLE_FRACTION * n)
    k1, k2, k3 = jax.random.split(key, 3)
    partners = jax.random.randint(k1, (b, k), 0, n - k)
    global_rand = jax.random.uniform(k2, (h, w))
    global_perm = jax.random.permutation(k3, n)
    return mask_ranking_loss_from_draws(pred_depth, pseudo_depth, dynamic_mask, partners, global_rand, global_perm)


def mask_ranking_loss_replay(
    pred_depth: Array,
    pseudo_depth: Array,
    dynamic_mask: Array,
    draws: Sequence[np.ndarray],
) -> Array:
    """The mask ranking loss fed recorded draws, in the original's call order: one partner
    array (k,) per batch element, then the uniform field (1, H, W) and the permutation (H·W,)."""
    b = pred_depth.shape[0]
    if len(draws) != b + 2:
        raise ValueError(f"draws must hold {b} partner arrays, a field and a permutation; got {len(draws)} arrays")
    partners = jnp.stack([jnp.asarray(np.asarray(x).reshape(-1)) for x in draws[:b]])
    return _mask_ranking_from_draws_jit(
        pred_depth, pseudo_depth, dynamic_mask, partners, jnp.asarray(draws[b]), jnp.asarray(draws[b + 1])
    )


_mask_ranking_from_draws_jit = jax.jit(mask_ranking_loss_from_draws)
