"""The ray caster behind the built-in synthetic dataset: nearest hits of a `Scene`'s room and
objects, Lambertian shading with hard shadows from one point light, and per-frame RGB, metric
depth, labels and simulated teacher pseudo depth (`render_frame`, `simulate_pseudo_depth`).
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import numpy as np

from borejax.data.rooms import (CEIL_ID, CEILING, FLOOR, FLOOR_ID, N_ROOM, PICTURE, WALL, WALL_X0, WALL_X1, WALL_Y0,
                                 WALL_Y1, Scene, candidates, fbm)


def _room_hit(scene: Scene, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exit distance of rays (origin o (3,), dirs d (3,N)) from inside the room box, and the id
    of the room surface they leave through."""
    n = d.shape[1]
    t_best = np.full(n, np.inf)
    surf = np.zeros(n, np.int64)
    for axis, (lo_id, hi_id) in enumerate([(WALL_X0, WALL_X1), (WALL_Y0, WALL_Y1), (FLOOR_ID, CEIL_ID)]):
        comp = np.where(np.abs(d[axis]) < 1e-12, 1e-12, d[axis])
        positive = comp > 0
        t = np.where(positive, scene.room[axis] - o[axis], -o[axis]) / comp
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        surf = np.where(closer, np.where(positive, hi_id, lo_id), surf)
    return t_best, surf


def cast(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit distance (in units of |dir|) and surface id for rays dirs (3, N) from origin (3,)."""
    t_best, surf = _room_hit(scene, origin, dirs)
    for j, obj in enumerate(scene.objects):
        idx = candidates(obj, origin, dirs)
        if idx.size == 0:
            continue
        t = obj.intersect(origin, dirs[:, idx])
        closer = t < t_best[idx]
        t_best[idx[closer]] = t[closer]
        surf[idx[closer]] = N_ROOM + j
    return t_best, surf


def _room_surface(scene: Scene, sid: int, p: np.ndarray):
    """Normal, texture coordinates, texture and class for points p (N,3) on room surface `sid`."""
    lx, ly, lz = scene.room
    axis, value, normal = {
        FLOOR_ID: (2, 0.0, (0, 0, 1)), CEIL_ID: (2, lz, (0, 0, -1)),
        WALL_X0: (0, 0.0, (1, 0, 0)), WALL_X1: (0, lx, (-1, 0, 0)),
        WALL_Y0: (1, 0.0, (0, 1, 0)), WALL_Y1: (1, ly, (0, -1, 0)),
    }[sid]
    p = p.copy()
    p[:, axis] = value  # exact plane coordinate: stable checker parity across frames
    texture = {FLOOR_ID: scene.floor, CEIL_ID: scene.ceiling}.get(sid) or scene.walls[sid - WALL_X0]
    cls = {FLOOR_ID: FLOOR, CEIL_ID: CEILING}.get(sid, WALL)
    return np.broadcast_to(np.asarray(normal, np.float64), p.shape), p, texture, cls


def _shade_points(scene: Scene, p: np.ndarray, surf: np.ndarray, need_color: bool):
    """Colour (albedo times lighting, (N,3) float32, or None) and class (N,) of hit points p (N,3)."""
    n_pts = len(p)
    label = np.zeros(n_pts, np.uint8)
    normals = np.zeros((n_pts, 3))
    albedo = np.zeros((n_pts, 3), np.float32)
    order = np.argsort(surf, kind="stable")
    ids, starts = np.unique(surf[order], return_index=True)
    for sid, idx in zip(ids, np.split(order, starts[1:])):
        pts = p[idx]
        col = None
        if sid < N_ROOM:
            n, local, texture, cls = _room_surface(scene, int(sid), pts)
            cls_arr = np.full(len(idx), cls, np.uint8)
            if need_color:
                col = texture.albedo(local)
            if sid >= WALL_X0:
                u = local[:, 1] if sid in (WALL_X0, WALL_X1) else local[:, 0]
                for pic in scene.pictures:
                    if pic.wall != sid:
                        continue
                    inside = (u >= pic.u_range[0]) & (u <= pic.u_range[1]) & (local[:, 2] >= pic.z_range[0]) & (local[:, 2] <= pic.z_range[1])
                    if inside.any():
                        cls_arr[inside] = PICTURE
                        if need_color:
                            col[inside] = pic.texture.albedo(local[inside])
        else:
            obj = scene.objects[int(sid) - N_ROOM]
            cls_arr = np.full(len(idx), obj.class_id, np.uint8)
            if need_color:
                n, local = obj.surface(pts)
                col = obj.texture.albedo(local)
        label[idx] = cls_arr
        if need_color:
            normals[idx] = n
            albedo[idx] = col
    if not need_color:
        return None, label

    to_light = (np.asarray(scene.light) - p).T.copy()  # (3, N), unnormalised: the light is at t = 1
    dist = np.sqrt(np.sum(to_light * to_light, axis=0))
    cos = np.maximum(np.einsum("ij,ji->i", normals, to_light) / dist, 0.0)
    lit = np.ones(n_pts, bool)
    shadow_origin = (p + normals * 1e-4).T.copy()
    for obj in scene.objects:
        idx = candidates(obj, shadow_origin, to_light)
        idx = idx[cos[idx] > 0]
        if idx.size:
            t = obj.intersect(shadow_origin[:, idx], to_light[:, idx])
            lit[idx[t < 1.0]] = False
    atten = np.minimum((2.2 / np.maximum(dist, 0.3)) ** 2, 1.6)
    shading = 0.32 + 0.78 * cos * atten * np.where(lit, 1.0, 0.12)
    return albedo * shading[:, None].astype(np.float32), label


@functools.lru_cache(maxsize=8)
def _camera_rays(height: int, width: int, fx: float, fy: float, cx: float, cy: float, ss: int) -> np.ndarray:
    """Camera-frame ray directions (3, H*W*ss*ss) with z = 1, pixel-major, sub-samples contiguous."""
    offsets = (np.arange(ss) + 0.5) / ss - 0.5 if ss > 1 else np.zeros(1)
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    u = np.broadcast_to(u[:, :, None, None] + offsets[None, None, None, :], (height, width, len(offsets), len(offsets)))
    v = np.broadcast_to(v[:, :, None, None] + offsets[None, None, :, None], (height, width, len(offsets), len(offsets)))
    rays = np.stack([((u - cx) / fx).ravel(), ((v - cy) / fy).ravel(), np.ones(u.size)])
    rays.setflags(write=False)
    return rays


def render_frame(scene: Scene, c2w: np.ndarray, K: np.ndarray, height: int, width: int, supersample: int = 2) -> dict:
    """Render one view: `rgb` uint8 (H,W,3), `depth` float32 metres (H,W), `label` uint8 (H,W).
    Depth and labels are those of the ray through each pixel centre; RGB averages ss x ss rays."""
    rot, origin = c2w[:3, :3], c2w[:3, 3]
    intr = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    centre = rot @ _camera_rays(height, width, *intr, 1)  # z = 1 in the camera: t is the depth
    t_c, s_c = cast(scene, origin, centre)
    _, label = _shade_points(scene, (origin[:, None] + t_c * centre).T, s_c, need_color=False)

    ss = supersample
    if ss > 1:
        sub = rot @ _camera_rays(height, width, *intr, ss)
        t_s, s_s = cast(scene, origin, sub)
    else:
        sub, t_s, s_s = centre, t_c, s_c
    color, _ = _shade_points(scene, (origin[:, None] + t_s * sub).T, s_s, need_color=True)
    color = color.reshape(height, width, ss * ss, 3).mean(axis=2)
    rgb = np.clip(np.round(color * 255.0), 0, 255).astype(np.uint8)
    return {"rgb": rgb, "depth": t_c.reshape(height, width).astype(np.float32), "label": label.reshape(height, width)}


def simulate_pseudo_depth(depth: np.ndarray, seed: Sequence[int]) -> np.ndarray:
    """What a large monocular teacher gives: disparity times a smooth low-frequency field, then an
    unknown affine map in disparity (per frame), back to depth. Boundaries stay sharp."""
    rng = np.random.default_rng(np.random.SeedSequence(list(seed)))
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")
    q = np.stack([u.ravel() / w * 2.0, v.ravel() / h * 2.0, np.full(h * w, rng.uniform(0, 100), np.float32)], axis=1)
    field = fbm(q + rng.uniform(-50, 50, 3).astype(np.float32), int(rng.integers(2**31 - 1)), octaves=2).reshape(h, w)
    warp = np.exp(0.15 * (2.0 * field - 1.0))  # within about +-15%
    disp = 1.0 / depth
    scale, shift = math.exp(rng.uniform(-0.7, 0.7)), rng.uniform(0.0, 0.25) * float(np.median(disp))
    pseudo_disp = scale * (disp * warp + shift)
    return (1.0 / pseudo_disp).astype(np.float32)
