"""Procedural rooms and their ray caster: the scenes, camera paths and renderer behind the built-in
synthetic dataset (`borejax.data.synthetic` writes them to disk).

Rooms have a floor, four walls, a ceiling and pictures on the walls, with 3-10 boxes, spheres and
cylinders; textures are functions of the surface point (value-noise fBm, checkers, wood-like
stripes) and shading is Lambertian from one point light with hard shadows, so a surface point has
the same colour in every frame. Everything is numpy and deterministic: the same seed gives the
same scene and the same pixels.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np


CLASS_NAMES = ("floor", "wall", "ceiling", "box", "sphere", "cylinder", "picture")
NUM_CLASSES = len(CLASS_NAMES)
FLOOR, WALL, CEILING, BOX, SPHERE, CYLINDER, PICTURE = range(NUM_CLASSES)

# NYU Depth v2 colour camera at 640x480 (the published calibration).
_NYU_K = (518.8579, 519.4696, 325.5824, 253.7362)

# Room surfaces are ids 0..5; objects follow from N_ROOM on; pictures are re-labelled wall hits.
FLOOR_ID, CEIL_ID, WALL_X0, WALL_X1, WALL_Y0, WALL_Y1 = range(6)
N_ROOM = 6
_EPS = 1e-6


def nyu_like_intrinsics(height: int, width: int) -> np.ndarray:
    """NYUv2's colour-camera K scaled from 640x480 to (height, width), integer pixel centres."""
    fx, fy, cx, cy = _NYU_K
    sx, sy = width / 640.0, height / 480.0
    return np.array(
        [[fx * sx, 0.0, (cx + 0.5) * sx - 0.5], [0.0, fy * sy, (cy + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]]
    )


# ----------------------------------------------------------------------------------------------
# Pose helpers (numpy; the same convention as borejax.geometry: R = Rx . Ry . Rz)


def euler_pose_matrix(pose: np.ndarray) -> np.ndarray:
    """(..., 6) pose vectors (tx, ty, tz, rx, ry, rz) -> (..., 3, 4) [R | t], R = Rx(rx) Ry(ry) Rz(rz)."""
    pose = np.asarray(pose, dtype=np.float64)
    rx, ry, rz = pose[..., 3], pose[..., 4], pose[..., 5]
    one, zero = np.ones_like(rx), np.zeros_like(rx)
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    mx = np.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).reshape(*rx.shape, 3, 3)
    my = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).reshape(*rx.shape, 3, 3)
    mz = np.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).reshape(*rx.shape, 3, 3)
    rot = mx @ my @ mz
    return np.concatenate([rot, pose[..., :3, None]], axis=-1)


def pose_vector(transform: np.ndarray) -> np.ndarray:
    """Inverse of `euler_pose_matrix`: a (3,4) or (4,4) rigid transform -> (6,) pose vector."""
    t = np.asarray(transform, dtype=np.float64)
    r = t[:3, :3]
    ry = math.asin(max(-1.0, min(1.0, r[0, 2])))
    rx = math.atan2(-r[1, 2], r[2, 2])
    rz = math.atan2(-r[0, 1], r[0, 0])
    return np.array([t[0, 3], t[1, 3], t[2, 3], rx, ry, rz])


def relative_pose(c2w_tgt: np.ndarray, c2w_ref: np.ndarray) -> np.ndarray:
    """T_ref_tgt (4x4): maps target-camera points into the reference camera frame."""
    def full(m):
        m = np.asarray(m, dtype=np.float64)
        return m if m.shape == (4, 4) else np.vstack([m[:3, :4], [0.0, 0.0, 0.0, 1.0]])

    return np.linalg.inv(full(c2w_ref)) @ full(c2w_tgt)


# ----------------------------------------------------------------------------------------------
# Procedural noise (value noise on an integer lattice, integer hashing: exact and deterministic)

_P1, _P2, _P3 = np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F)
_M1, _M2 = np.uint32(0x7FEB352D), np.uint32(0x846CA68B)


def _mix(h: np.ndarray) -> np.ndarray:
    h ^= h >> np.uint32(16)
    h *= _M1
    h ^= h >> np.uint32(15)
    h *= _M2
    h ^= h >> np.uint32(16)
    return h


def value_noise(q: np.ndarray, seed: int) -> np.ndarray:
    """Smooth noise in [0, 1] at points q (N, 3) (float32); lattice spacing 1."""
    f = np.floor(q)
    i = f.astype(np.int32).view(np.uint32)
    t = q - f
    u = t * t * (3.0 - 2.0 * t)
    hx0, hy0, hz0 = i[:, 0] * _P1, i[:, 1] * _P2, i[:, 2] * _P3
    hx1, hy1, hz1 = hx0 + _P1, hy0 + _P2, hz0 + _P3
    s = np.uint32(seed & 0xFFFFFFFF)
    scale = np.float32(1.0 / (1 << 24))

    def corner(hx, hy, hz):
        return (_mix(hx ^ hy ^ hz ^ s) >> np.uint32(8)).astype(np.float32) * scale

    ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
    x00 = corner(hx0, hy0, hz0)
    x00 += (corner(hx1, hy0, hz0) - x00) * ux
    x10 = corner(hx0, hy1, hz0)
    x10 += (corner(hx1, hy1, hz0) - x10) * ux
    x01 = corner(hx0, hy0, hz1)
    x01 += (corner(hx1, hy0, hz1) - x01) * ux
    x11 = corner(hx0, hy1, hz1)
    x11 += (corner(hx1, hy1, hz1) - x11) * ux
    y0 = x00 + (x10 - x00) * uy
    y1 = x01 + (x11 - x01) * uy
    return y0 + (y1 - y0) * uz


def fbm(q: np.ndarray, seed: int, octaves: int, lacunarity: float = 2.2, gain: float = 0.55) -> np.ndarray:
    """Fractal sum of value noise (coarse to fine), contrast-stretched back to about [0, 1]."""
    total = np.zeros(q.shape[0], np.float32)
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        total += np.float32(amp) * value_noise(q * np.float32(lacunarity**o), seed + 7919 * o)
        norm += amp
        amp *= gain
    return np.clip((total / np.float32(norm) - 0.5) * 2.2 + 0.5, 0.0, 1.0)


# ----------------------------------------------------------------------------------------------
# Scene description


@dataclasses.dataclass(frozen=True)
class Texture:
    kind: str  # "fbm", "checker" or "stripes"
    color1: tuple[float, float, float]
    color2: tuple[float, float, float]
    scale: float  # metres: fBm base cell, checker tile or stripe period
    seed: int
    offset: tuple[float, float, float]
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def albedo(self, p: np.ndarray) -> np.ndarray:
        """RGB albedo (N, 3) float32 at surface points p (N, 3) in this surface's own coordinates."""
        q = (p.astype(np.float32) + np.asarray(self.offset, np.float32)) / np.float32(self.scale)
        c1, c2 = np.asarray(self.color1, np.float32), np.asarray(self.color2, np.float32)
        if self.kind == "fbm":
            v = fbm(q, self.seed, octaves=4)
            return c1 + (c2 - c1) * v[:, None]
        # The patterned kinds get an fBm modulation too, so every surface has texture at several scales.
        detail = 0.7 + 0.6 * fbm(q * np.float32(1.7), self.seed + 1, octaves=3)
        if self.kind == "checker":
            parity = (np.floor(q).astype(np.int64).sum(axis=1) & 1).astype(np.float32)
            return (c1 + (c2 - c1) * parity[:, None]) * detail[:, None]
        if self.kind == "stripes":
            phase = q @ np.asarray(self.direction, np.float32) + 1.5 * fbm(q * np.float32(0.35), self.seed + 2, 2)
            v = 0.5 + 0.5 * np.sin(np.float32(2.0 * np.pi) * phase)
            return (c1 + (c2 - c1) * v[:, None]) * detail[:, None]
        raise ValueError(f"unknown texture kind {self.kind!r}")


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Rays are (3, N) arrays (one row per component: fast elementwise maths); an origin is (3,) or (3, N).
# `intersect` returns the hit distance t along d (inf on a miss); `bound` a sphere enclosing the
# object, used to skip the exact test for rays that cannot hit it.


@dataclasses.dataclass(frozen=True)
class Box:
    """Box standing on the floor: centre, half extents, rotation about the vertical axis."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float
    texture: Texture
    class_id: int = BOX

    def bound(self) -> tuple[np.ndarray, float]:
        return np.asarray(self.center), float(np.linalg.norm(self.half))

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        px, py, pz = o[0] - self.center[0], o[1] - self.center[1], o[2] - self.center[2]
        local_o = (c * px + s * py, -s * px + c * py, pz)
        local_d = (c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2])
        tnear, tfar = -np.inf, np.inf
        for ol, dl, h in zip(local_o, local_d, self.half):
            inv = 1.0 / np.where(np.abs(dl) < 1e-12, 1e-12, dl)
            t1, t2 = (-h - ol) * inv, (h - ol) * inv
            tnear = np.maximum(tnear, np.minimum(t1, t2))
            tfar = np.minimum(tfar, np.maximum(t1, t2))
        return np.where((tnear <= tfar) & (tnear > _EPS), tnear, np.inf)

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World normals (N,3) and face-snapped local coordinates (N,3) of points p (N,3) on the box."""
        rot = _rot_z(self.yaw)
        pl = (p - np.asarray(self.center)) @ rot  # rows: R^T (p - c)
        h = np.asarray(self.half)
        axis = np.argmax(np.abs(pl) / h, axis=1)
        rows = np.arange(len(p))
        sign = np.sign(pl[rows, axis])
        pl[rows, axis] = sign * h[axis]  # snap onto the face: stable checker parity
        n_local = np.zeros_like(pl)
        n_local[rows, axis] = sign
        return n_local @ rot.T, pl


@dataclasses.dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    texture: Texture
    class_id: int = SPHERE

    def bound(self) -> tuple[np.ndarray, float]:
        return np.asarray(self.center), self.radius

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        wx, wy, wz = o[0] - self.center[0], o[1] - self.center[1], o[2] - self.center[2]
        a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        b = wx * d[0] + wy * d[1] + wz * d[2]
        c = wx * wx + wy * wy + wz * wz - self.radius**2
        disc = b * b - a * c
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        return np.where((disc > 0) & (t > _EPS), t, np.inf)

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        local = p - np.asarray(self.center)
        return local / np.linalg.norm(local, axis=1, keepdims=True), local


@dataclasses.dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder: centre of its base disc, radius, height."""

    base: tuple[float, float, float]
    radius: float
    height: float
    texture: Texture
    class_id: int = CYLINDER

    def bound(self) -> tuple[np.ndarray, float]:
        centre = np.asarray(self.base) + np.array([0.0, 0.0, self.height / 2])
        return centre, math.hypot(self.radius, self.height / 2)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        ox, oy, oz = o[0] - self.base[0], o[1] - self.base[1], o[2] - self.base[2]
        dx, dy, dz = d[0], d[1], d[2]
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - self.radius**2
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        z_side = oz + t_side * dz
        best = np.where((disc > 0) & (a > 1e-12) & (t_side > _EPS) & (z_side >= 0) & (z_side <= self.height), t_side, np.inf)
        inv_dz = 1.0 / np.where(np.abs(dz) < 1e-12, 1e-12, dz)
        for zc in (0.0, self.height):
            t_cap = (zc - oz) * inv_dz
            inside = (ox + t_cap * dx) ** 2 + (oy + t_cap * dy) ** 2 <= self.radius**2
            best = np.where((t_cap > _EPS) & inside & (t_cap < best), t_cap, best)
        return best

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        local = p - np.asarray(self.base)
        rho = np.hypot(local[:, 0], local[:, 1])
        dz_top, dz_bot = np.abs(local[:, 2] - self.height), np.abs(local[:, 2])
        on_cap = np.minimum(dz_top, dz_bot) < np.abs(rho - self.radius)
        top = dz_top < dz_bot
        n = np.zeros_like(local)
        side = ~on_cap
        n[side, 0] = local[side, 0] / np.maximum(rho[side], 1e-12)
        n[side, 1] = local[side, 1] / np.maximum(rho[side], 1e-12)
        n[on_cap, 2] = np.where(top[on_cap], 1.0, -1.0)
        local[on_cap, 2] = np.where(top[on_cap], self.height, 0.0)
        return n, local


def candidates(obj, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Indices of rays whose line passes within the object's bounding sphere, in front of o."""
    centre, radius = obj.bound()
    wx, wy, wz = centre[0] - o[0], centre[1] - o[1], centre[2] - o[2]
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = wx * d[0] + wy * d[1] + wz * d[2]
    w2 = wx * wx + wy * wy + wz * wz
    near = (w2 * a - b * b <= (radius * radius) * a) & ((b > 0) | (w2 <= radius * radius))
    return np.flatnonzero(near)


@dataclasses.dataclass(frozen=True)
class Picture:
    """A flat rectangle on a wall (its own class and texture): u is the horizontal wall axis."""

    wall: int
    u_range: tuple[float, float]
    z_range: tuple[float, float]
    texture: Texture


@dataclasses.dataclass(frozen=True)
class Scene:
    room: tuple[float, float, float]
    light: tuple[float, float, float]
    floor: Texture
    ceiling: Texture
    walls: tuple[Texture, ...]  # x=0, x=Lx, y=0, y=Ly
    objects: tuple
    pictures: tuple[Picture, ...]
    c2w: np.ndarray  # (F, 4, 4) camera-to-world per frame


# ----------------------------------------------------------------------------------------------
# Scene sampling


def _color(rng: np.random.Generator, lo: float = 0.12, hi: float = 0.95) -> tuple[float, float, float]:
    return tuple(float(v) for v in rng.uniform(lo, hi, 3))


def _texture(rng: np.random.Generator, kinds: Sequence[str], scale_range=(0.2, 0.6)) -> Texture:
    kind = str(kinds[rng.integers(len(kinds))])
    c1 = _color(rng)
    # Second colour: a clearly different shade, so photometric matching has contrast to work with.
    c2 = tuple(float(np.clip(v * rng.uniform(0.25, 0.6) + rng.uniform(-0.1, 0.25), 0.03, 1.0)) for v in c1)
    if kind == "checker":
        scale = rng.uniform(0.15, 0.5)
    elif kind == "stripes":
        scale = rng.uniform(0.08, 0.35)
    else:
        scale = rng.uniform(*scale_range)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return Texture(
        kind=kind,
        color1=c1,
        color2=c2,
        scale=float(scale),
        seed=int(rng.integers(0, 2**31 - 1)),
        offset=tuple(float(v) for v in rng.uniform(-50.0, 50.0, 3)),
        direction=tuple(float(v) for v in direction),
    )


def _camera_matrix(position, yaw: float, pitch: float, roll: float) -> np.ndarray:
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, down, forward, position
    return m


def _trajectory(rng: np.random.Generator, room: np.ndarray, n_frames: int, stride: int):
    """Constant-speed camera path (a Lissajous curve re-sampled by arc length) and smooth yaw,
    pitch and roll. Returns the camera-to-world matrices and dense path points (for keep-out)."""
    lx, ly, _ = room
    amp = np.array([rng.uniform(0.3, 0.75), rng.uniform(0.3, 0.75)])
    amp = np.minimum(amp, np.array([lx, ly]) / 2.0 - 0.9)
    center = np.array([lx / 2 + rng.uniform(-0.25, 0.25), ly / 2 + rng.uniform(-0.25, 0.25)])
    freqs = [(1, 2), (2, 1), (1, 1), (2, 3), (3, 2)][rng.integers(5)]
    phase = rng.uniform(0, 2 * np.pi, 3)
    height = rng.uniform(1.0, 1.55)
    bob, bob_freq = rng.uniform(0.03, 0.1), int(rng.integers(1, 4))
    s = np.linspace(0.0, 2 * np.pi, 4097)
    pts = np.stack(
        [
            center[0] + amp[0] * np.sin(freqs[0] * s + phase[0]),
            center[1] + amp[1] * np.sin(freqs[1] * s + phase[1]),
            height + bob * np.sin(bob_freq * s + phase[2]),
        ],
        axis=1,
    )
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    speed = rng.uniform(0.05, 0.09)  # metres between consecutive frames
    steps = np.arange(n_frames) * stride
    arc_pos = np.mod(rng.uniform(0, arc[-1]) + speed * steps, arc[-1])
    pos = np.stack([np.interp(arc_pos, arc, pts[:, k]) for k in range(3)], axis=1)

    yaw0 = rng.uniform(-np.pi, np.pi)
    yaw_amp, yaw_period, yaw_phase = rng.uniform(0.15, 0.4), rng.uniform(70, 130), rng.uniform(0, 2 * np.pi)
    pitch0, roll_amp = rng.uniform(-0.6, -0.25), rng.uniform(0.0, 0.05)
    tph = rng.uniform(0, 2 * np.pi, 2)
    c2w = np.stack(
        [
            _camera_matrix(
                pos[i],
                yaw0 + yaw_amp * math.sin(2 * np.pi * steps[i] / yaw_period + yaw_phase),
                pitch0 + 0.05 * math.sin(2 * np.pi * steps[i] / 90.0 + tph[0]),
                roll_amp * math.sin(2 * np.pi * steps[i] / 80.0 + tph[1]),
            )
            for i in range(n_frames)
        ]
    )
    return c2w, pts, yaw0


def make_scene(seed: Sequence[int], n_frames: int, stride: int = 1) -> Scene:
    """Sample a room, its objects, textures, light and camera trajectory from `seed` (a
    SeedSequence entropy tuple)."""
    rng = np.random.default_rng(np.random.SeedSequence(list(seed)))
    room = np.array([rng.uniform(3.5, 6.0), rng.uniform(3.2, 5.5), rng.uniform(2.5, 3.1)])
    lx, ly, lz = room
    light = (float(rng.uniform(0.3, 0.7) * lx), float(rng.uniform(0.3, 0.7) * ly), float(lz - rng.uniform(0.15, 0.4)))
    floor = _texture(rng, ["checker", "stripes", "fbm"])
    ceiling = _texture(rng, ["fbm"], scale_range=(0.4, 0.9))
    wall_kind = _texture(rng, ["fbm", "stripes", "checker"])
    walls = tuple(dataclasses.replace(wall_kind, seed=wall_kind.seed + k, offset=tuple(
        float(v) for v in rng.uniform(-50, 50, 3))) for k in range(4))
    c2w, path, yaw0 = _trajectory(rng, room, n_frames, stride)
    path_xy = path[::16, :2]

    objects: list = []
    footprints: list[tuple[np.ndarray, float]] = []
    boxes: list[Box] = []
    for _ in range(int(rng.integers(3, 11))):
        kind = ("box", "sphere", "cylinder")[int(rng.choice(3, p=[0.45, 0.25, 0.30]))]
        texture = _texture(rng, ["fbm", "checker", "stripes"])
        if kind == "sphere" and boxes and rng.uniform() < 0.3:
            box = boxes[int(rng.integers(len(boxes)))]
            r = float(min(rng.uniform(0.12, 0.35), min(box.half[:2])))
            objects.append(Sphere((box.center[0], box.center[1], 2 * box.half[2] + r), r, texture))
            continue
        if kind == "box":
            half = (rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.5), rng.uniform(0.2, 0.8))
            radius = math.hypot(half[0], half[1])
        elif kind == "sphere":
            radius = rng.uniform(0.15, 0.45)
        else:
            radius, cyl_h = rng.uniform(0.08, 0.35), rng.uniform(0.3, 1.8)
        for _attempt in range(200):
            if rng.uniform() < 0.7:  # mostly in front of where the camera looks, so objects are seen
                ang = yaw0 + rng.uniform(-0.6, 0.6)
                dist = rng.uniform(0.9, 3.0)
                xy = path_xy.mean(axis=0) + dist * np.array([math.cos(ang), math.sin(ang)])
            else:
                xy = rng.uniform([0, 0], [lx, ly])
            if np.any(xy - radius < 0.05) or xy[0] + radius > lx - 0.05 or xy[1] + radius > ly - 0.05:
                continue
            if np.min(np.linalg.norm(path_xy - xy, axis=1)) < radius + 0.45:
                continue
            if any(np.linalg.norm(xy - c) < radius + r + 0.05 for c, r in footprints):
                continue
            break
        else:
            continue
        footprints.append((xy, radius))
        if kind == "box":
            box = Box((float(xy[0]), float(xy[1]), float(half[2])), tuple(float(h) for h in half), float(rng.uniform(0, np.pi)), texture)
            boxes.append(box)
            objects.append(box)
        elif kind == "sphere":
            objects.append(Sphere((float(xy[0]), float(xy[1]), float(radius)), float(radius), texture))
        else:
            objects.append(Cylinder((float(xy[0]), float(xy[1]), 0.0), float(radius), float(cyl_h), texture))

    pictures = []
    for _ in range(int(rng.integers(0, 4))):
        wall = int(rng.integers(4))
        length = lx if wall >= 2 else ly
        width, height = rng.uniform(0.4, min(1.2, length - 0.4)), rng.uniform(0.3, 0.9)
        u0 = rng.uniform(0.2, length - width - 0.2)
        z0 = rng.uniform(0.8, min(1.6, lz - height - 0.1))
        pictures.append(Picture(WALL_X0 + wall, (float(u0), float(u0 + width)), (float(z0), float(z0 + height)),
                                _texture(rng, ["fbm", "checker", "stripes"], scale_range=(0.1, 0.3))))
    return Scene(tuple(float(v) for v in room), light, floor, ceiling, walls, tuple(objects), tuple(pictures), c2w)
