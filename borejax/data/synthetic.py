"""Procedural synthetic indoor video: the dataset borejax trains on when given nothing else.

A deterministic numpy ray caster renders rooms (floor, four walls, ceiling, pictures on the walls)
with 3-10 boxes, spheres and cylinders, seen by a camera that moves smoothly through the room.
Textures are functions of the surface point in room / object coordinates (value-noise fBm at several
scales, checkers, wood-like stripes) and shading is Lambertian from one fixed point light with hard
shadows, so a surface point has the same colour in every frame: warping a frame with the true depth
and relative pose reproduces its neighbour, which is what self-supervised training needs.

Per frame it stores RGB, metric depth, semantic labels, and simulated teacher pseudo depth: the true
disparity times a smooth low-frequency field, then an unknown per-frame affine map in disparity
(scale and shift), converted back to depth. Depth edges stay exactly where the true ones are.

Output layout (SC-Depth style; `<s>` is a scene, `<f>` a 6-digit frame number)::

    DIR/README.txt                 this layout, in words
    DIR/synthetic.json             the generator settings (version, sizes, seed)
    DIR/classes.txt                one semantic class name per line; line i is label i
    DIR/training/train.txt         training scene names, one per line
    DIR/training/val.txt           validation scene names
    DIR/training/<s>/<f>.png       RGB frames, 8-bit
    DIR/training/<s>/cam.txt       3x3 K at the stored resolution
    DIR/training/<s>/poses.txt     camera-to-world 3x4 [R|t] per frame, 12 numbers per line, row-major;
                                   camera axes x right, y down, z forward; world z up, metres
    DIR/training/<s>/depth/<f>.png GT depth, uint16, metres x 5000 (NYU convention)
    DIR/training/<s>/label/<f>.png semantic labels, uint8 (see classes.txt)
    DIR/training/<s>/pseudo_depth/<f>.png   pseudo depth, uint16, arbitrary per-frame unit
    DIR/training/<s>/pseudo_depth/scale.txt "<f>.png <units per count>" per line: pseudo depth in its
                                   own (unknown-affine) unit is count x scale; only its shape matters
    DIR/testing/color/<s>_<f>.png  held-out scenes, RGB
    DIR/testing/depth/<s>_<f>.png  their GT depth, uint16, metres x 5000
    DIR/.complete                  written last: the dataset is finished

Same settings -> byte-identical files (fixed png compression, fixed float formatting, per-scene
seeds that do not depend on the number of worker processes).

Example::

    python -m borejax.data.synthetic --output /tmp/synth --scenes 3 --frames 12 \\
        --height 128 --width 160 --seed 3
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import multiprocessing
import os
import pathlib
import re
import shutil
import sys
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from typing import Sequence

import numpy as np

from borejax.data import DataError, check_not_starting_worker
from borejax.data import io as dio
from borejax.data.folders import LABEL_DIR, PSEUDO_DIR

FORMAT_VERSION = 1
CLASS_NAMES = ("floor", "wall", "ceiling", "box", "sphere", "cylinder", "picture")
NUM_CLASSES = len(CLASS_NAMES)
FLOOR, WALL, CEILING, BOX, SPHERE, CYLINDER, PICTURE = range(NUM_CLASSES)
DEPTH_PNG_SCALE = 5000.0  # NYU convention: uint16 / 5000 -> metres (so at most 13.1 m)
MARKER = ".complete"
ENV_VAR = "BOREJAX_DATA"

# NYU Depth v2 colour camera at 640x480 (the published calibration).
_NYU_K = (518.8579, 519.4696, 325.5824, 253.7362)

# Room surfaces are ids 0..5; objects follow from _N_ROOM on; pictures are re-labelled wall hits.
_FLOOR_ID, _CEIL_ID, _WALL_X0, _WALL_X1, _WALL_Y0, _WALL_Y1 = range(6)
_N_ROOM = 6
_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Sizes of a synthetic dataset (`python -m borejax.data.synthetic`'s defaults). The built-in
    training set is `BUILTIN`, below."""

    scenes: int = 10
    val_scenes: int = 2
    test_scenes: int = 2
    frames: int = 48
    test_frames: int = 20
    height: int = 128
    width: int = 160
    seed: int = 0
    supersample: int = 2  # RGB is rendered at supersample^2 rays per pixel and box-filtered
    test_stride: int = 3  # held-out scenes keep every test_stride-th frame of their trajectory

    def validate(self) -> None:
        if self.scenes < 1 or self.val_scenes < 0 or self.test_scenes < 0:
            raise DataError(f"scene counts must be >= 1 (train) and >= 0 (val, test), got {self}")
        if self.frames < 3:
            raise DataError(f"--frames must be >= 3 (a sample is frames t-1, t, t+1), got {self.frames}")
        if self.test_scenes and self.test_frames < 1:
            raise DataError(f"--test-frames must be >= 1, got {self.test_frames}")
        if self.height < 8 or self.width < 8:
            raise DataError(f"--height/--width must be >= 8, got {self.height}x{self.width}")
        if self.supersample < 1 or self.test_stride < 1:
            raise DataError("supersample and test_stride must be >= 1")

    def to_json(self) -> str:
        return json.dumps({"format_version": FORMAT_VERSION, **dataclasses.asdict(self)}, sort_keys=True, indent=1) + "\n"


# The built-in training set (`ensure_default_dataset`, the trainer's default; about 45 s on 2
# cores): 100 training and 8 validation rooms of 10 frames, 4 held-out rooms of 20 frames. Many
# short rooms rather than a few long ones: a network trained on 10 rooms learns those rooms, not
# depth (BENCHMARKS.md, fifteenth session).
BUILTIN = SyntheticConfig(scenes=100, val_scenes=8, test_scenes=4, frames=10)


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


def _candidates(obj, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Indices of rays whose line passes within the object's bounding sphere, in front of o."""
    centre, radius = obj.bound()
    wx, wy, wz = centre[0] - o[0], centre[1] - o[1], centre[2] - o[2]
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = wx * d[0] + wy * d[1] + wz * d[2]
    w2 = wx * wx + wy * wy + wz * wz
    near = (w2 * a - b * b <= (radius * radius) * a) & ((b > 0) | (w2 <= radius * radius))
    return np.flatnonzero(near)


def _subset(o: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return o if o.ndim == 1 else o[:, idx]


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
        pictures.append(Picture(_WALL_X0 + wall, (float(u0), float(u0 + width)), (float(z0), float(z0 + height)),
                                _texture(rng, ["fbm", "checker", "stripes"], scale_range=(0.1, 0.3))))
    return Scene(tuple(float(v) for v in room), light, floor, ceiling, walls, tuple(objects), tuple(pictures), c2w)


# ----------------------------------------------------------------------------------------------
# Rendering


def _room_hit(scene: Scene, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exit distance of rays (origin o (3,), dirs d (3,N)) from inside the room box, and the id
    of the room surface they leave through."""
    n = d.shape[1]
    t_best = np.full(n, np.inf)
    surf = np.zeros(n, np.int64)
    for axis, (lo_id, hi_id) in enumerate([(_WALL_X0, _WALL_X1), (_WALL_Y0, _WALL_Y1), (_FLOOR_ID, _CEIL_ID)]):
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
        idx = _candidates(obj, origin, dirs)
        if idx.size == 0:
            continue
        t = obj.intersect(origin, dirs[:, idx])
        closer = t < t_best[idx]
        t_best[idx[closer]] = t[closer]
        surf[idx[closer]] = _N_ROOM + j
    return t_best, surf


def _room_surface(scene: Scene, sid: int, p: np.ndarray):
    """Normal, texture coordinates, texture and class for points p (N,3) on room surface `sid`."""
    lx, ly, lz = scene.room
    axis, value, normal = {
        _FLOOR_ID: (2, 0.0, (0, 0, 1)), _CEIL_ID: (2, lz, (0, 0, -1)),
        _WALL_X0: (0, 0.0, (1, 0, 0)), _WALL_X1: (0, lx, (-1, 0, 0)),
        _WALL_Y0: (1, 0.0, (0, 1, 0)), _WALL_Y1: (1, ly, (0, -1, 0)),
    }[sid]
    p = p.copy()
    p[:, axis] = value  # exact plane coordinate: stable checker parity across frames
    texture = {_FLOOR_ID: scene.floor, _CEIL_ID: scene.ceiling}.get(sid) or scene.walls[sid - _WALL_X0]
    cls = {_FLOOR_ID: FLOOR, _CEIL_ID: CEILING}.get(sid, WALL)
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
        if sid < _N_ROOM:
            n, local, texture, cls = _room_surface(scene, int(sid), pts)
            cls_arr = np.full(len(idx), cls, np.uint8)
            if need_color:
                col = texture.albedo(local)
            if sid >= _WALL_X0:
                u = local[:, 1] if sid in (_WALL_X0, _WALL_X1) else local[:, 0]
                for pic in scene.pictures:
                    if pic.wall != sid:
                        continue
                    inside = (u >= pic.u_range[0]) & (u <= pic.u_range[1]) & (local[:, 2] >= pic.z_range[0]) & (local[:, 2] <= pic.z_range[1])
                    if inside.any():
                        cls_arr[inside] = PICTURE
                        if need_color:
                            col[inside] = pic.texture.albedo(local[inside])
        else:
            obj = scene.objects[int(sid) - _N_ROOM]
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
        idx = _candidates(obj, shadow_origin, to_light)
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


# ----------------------------------------------------------------------------------------------
# Dataset writing

_TRAIN, _TEST = 0, 1


def _scene_names(cfg: SyntheticConfig):
    train = [f"scene_{i:03d}" for i in range(cfg.scenes)]
    val = [f"scene_{cfg.scenes + i:03d}" for i in range(cfg.val_scenes)]
    test = [f"test_{i:03d}" for i in range(cfg.test_scenes)]
    return train, val, test


def _scene_for(cfg: SyntheticConfig, kind: int, index: int) -> Scene:
    if kind == _TRAIN:
        return make_scene((cfg.seed, _TRAIN, index), cfg.frames, 1)
    return make_scene((cfg.seed, _TEST, index), cfg.test_frames, cfg.test_stride)


def _render_chunk(args) -> list[tuple[int, float]]:
    """Render frames [start, stop) of one scene into `folder`; returns (frame, pseudo scale)."""
    cfg, kind, index, start, stop, root, name = args
    scene = _scene_for(cfg, kind, index)
    K = nyu_like_intrinsics(cfg.height, cfg.width)
    root = pathlib.Path(root)
    scales = []
    for f in range(start, stop):
        out = render_frame(scene, scene.c2w[f], K, cfg.height, cfg.width, cfg.supersample)
        depth_png = np.clip(np.round(out["depth"].astype(np.float64) * DEPTH_PNG_SCALE), 0, 65535).astype(np.uint16)
        if kind == _TRAIN:
            folder = root / "training" / name
            dio.write_png(folder / f"{f:06d}.png", out["rgb"], rgb=True)
            dio.write_png(folder / "depth" / f"{f:06d}.png", depth_png)
            dio.write_png(folder / LABEL_DIR / f"{f:06d}.png", out["label"])
            pseudo = simulate_pseudo_depth(out["depth"], (cfg.seed, 2, index, f))
            scale = float(pseudo.max()) / 65535.0
            dio.write_png(folder / PSEUDO_DIR / f"{f:06d}.png",
                          np.clip(np.round(pseudo / scale), 1, 65535).astype(np.uint16))
            scales.append((f, scale))
        else:
            dio.write_png(root / "testing" / "color" / f"{name}_{f:06d}.png", out["rgb"], rgb=True)
            dio.write_png(root / "testing" / "depth" / f"{name}_{f:06d}.png", depth_png)
    return scales


_README = """borejax synthetic dataset (procedural indoor video), format version {version}.

training/train.txt, training/val.txt  scene names (one per line) for training / validation
training/<scene>/<frame>.png          RGB, 8-bit
training/<scene>/cam.txt              3x3 K at the stored resolution ({height}x{width})
training/<scene>/poses.txt            camera-to-world 3x4 [R|t] per frame (12 numbers, row-major);
                                      camera x right, y down, z forward; world z up; metres
training/<scene>/depth/<frame>.png    ground-truth depth, uint16 = metres x 5000
training/<scene>/label/<frame>.png    semantic labels, uint8, classes in classes.txt
training/<scene>/pseudo_depth/<frame>.png  simulated teacher depth, uint16, unknown per-frame affine
                                      (in disparity) and smooth warp of the truth; sharp boundaries
training/<scene>/pseudo_depth/scale.txt    "<file> <units per count>" per frame
testing/color/<scene>_<frame>.png     held-out scenes, RGB
testing/depth/<scene>_<frame>.png     their ground truth, uint16 = metres x 5000
"""


def generate(output: str | os.PathLike, config: SyntheticConfig = SyntheticConfig(), *, workers: int | None = None,
             progress: bool = True, overwrite: bool = False) -> pathlib.Path:
    """Render a dataset into `output` (through a temporary folder renamed at the end)."""
    from tqdm import tqdm

    check_not_starting_worker("borejax.data.synthetic.generate")
    config.validate()
    output = pathlib.Path(output)
    train, val, test = _scene_names(config)
    K = nyu_like_intrinsics(config.height, config.width)
    chunk = 8
    tasks = []
    for i, name in enumerate(train + val):
        tasks += [(config, _TRAIN, i, a, min(a + chunk, config.frames), None, name) for a in range(0, config.frames, chunk)]
    for i, name in enumerate(test):
        tasks += [(config, _TEST, i, a, min(a + chunk, config.test_frames), None, name) for a in range(0, config.test_frames, chunk)]
    total = len(train + val) * config.frames + len(test) * config.test_frames
    workers = max(1, min(os.cpu_count() or 1, 2) if workers is None else workers)

    with dio.atomic_directory(output, overwrite=overwrite) as tmp:
        dio.write_text(tmp / "synthetic.json", config.to_json())
        dio.write_text(tmp / "README.txt", _README.format(version=FORMAT_VERSION, height=config.height, width=config.width))
        dio.write_text(tmp / "classes.txt", "".join(c + "\n" for c in CLASS_NAMES))
        dio.write_text(tmp / "training" / "train.txt", "".join(n + "\n" for n in train))
        dio.write_text(tmp / "training" / "val.txt", "".join(n + "\n" for n in val))
        if test:
            (tmp / "testing" / "color").mkdir(parents=True)
            (tmp / "testing" / "depth").mkdir(parents=True)
        tasks = [t[:5] + (str(tmp),) + t[6:] for t in tasks]
        scales: dict[str, list] = {n: [] for n in train + val}
        bar = tqdm(total=total, desc=f"rendering synthetic dataset into {output}", unit="frame", disable=not progress)
        if workers == 1:
            results = map(_render_chunk, tasks)
            pool = None
        else:
            # spawn: safe even when the caller has already started JAX's threads. An executor, not
            # multiprocessing.Pool: Pool replaces a worker that dies (killed for memory, or failing
            # as it starts: check_not_starting_worker) and then waits forever for its chunk.
            pool = futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
            results = pool.map(_render_chunk, tasks)
        try:
            for task, res in zip(tasks, results):
                if task[1] == _TRAIN:
                    scales[task[6]] += res
                bar.update(task[4] - task[3])
        except BrokenProcessPool as e:
            raise DataError(f"rendering {output}: a worker process died (killed for memory? or a script that calls "
                            "this at its top level instead of under `if __name__ == \"__main__\":`; "
                            "see the worker's error above)") from e
        finally:
            bar.close()
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        for i, name in enumerate(train + val):
            folder = tmp / "training" / name
            scene = _scene_for(config, _TRAIN, i)
            dio.write_text(folder / "cam.txt", dio.format_matrix(K))
            dio.write_text(folder / "poses.txt", dio.format_matrix(scene.c2w[:, :3, :4].reshape(-1, 12)))
            dio.write_text(folder / PSEUDO_DIR / "scale.txt",
                           "".join(f"{f:06d}.png {s:.9g}\n" for f, s in sorted(scales[name])))
        dio.write_text(tmp / MARKER, config.to_json())
    return output


def default_cache_dir() -> pathlib.Path:
    """Where the built-in dataset lives: $BOREJAX_DATA, else $XDG_CACHE_HOME/borejax/synthetic-v<N>."""
    if os.environ.get(ENV_VAR):
        return pathlib.Path(os.environ[ENV_VAR]).expanduser()
    base = pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache")
    return base / "borejax" / f"synthetic-v{FORMAT_VERSION}"


def _is_complete(root: pathlib.Path, config: SyntheticConfig) -> bool:
    marker = root / MARKER
    return marker.is_file() and marker.read_text() == config.to_json()


def ensure_default_dataset(cache_dir: str | os.PathLike | None = None, *, config: SyntheticConfig | None = None,
                           progress: bool = True) -> pathlib.Path:
    """Path of the built-in synthetic dataset (SC-Depth layout; `BUILTIN` unless `config` is
    given), rendering it on first use.

    `cache_dir` is the dataset folder itself; default `$BOREJAX_DATA`, else
    `~/.cache/borejax/synthetic-v1`. A folder whose `.complete` marker is missing or records other
    settings (an interrupted or older run) is rendered again; a folder that is not a borejax
    synthetic dataset at all is never deleted (DataError). Rendering uses spawned worker processes,
    so a script calling this must do so under `if __name__ == "__main__":`."""
    import fcntl

    config = config or BUILTIN
    root = pathlib.Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    if _is_complete(root, config):
        print(f"borejax: synthetic dataset at {root}", file=sys.stderr)
        return root
    check_not_starting_worker("ensure_default_dataset")  # before the lock: the parent holds it
    root.parent.mkdir(parents=True, exist_ok=True)
    lock_path = root.parent / f".{root.name}.lock"
    with open(lock_path, "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:  # another process (e.g. a pytest worker) is rendering it
            print(f"borejax: waiting for another process to finish rendering {root} (lock {lock_path})",
                  file=sys.stderr, flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        if _is_complete(root, config):
            print(f"borejax: synthetic dataset at {root}", file=sys.stderr)
            return root
        # Holding the lock, no render into `root` is running: temporary folders left beside it were
        # a killed run's (atomic_directory cleans up only after an exception).
        ours_partial = re.compile(rf"\.{re.escape(root.name)}\.[^.]+\.partial")  # atomic_directory's names
        for stale in root.parent.iterdir():
            if ours_partial.fullmatch(stale.name):
                shutil.rmtree(stale, ignore_errors=True)
        if root.exists():
            ours = (root / "synthetic.json").is_file() or (root.is_dir() and not any(root.iterdir()))
            if not ours:
                raise DataError(f"{root}: exists but is not a borejax synthetic dataset (no {MARKER} or "
                                f"synthetic.json); remove it or point {ENV_VAR} / cache_dir elsewhere")
        print(f"borejax: rendering the synthetic dataset into {root} (first use)", file=sys.stderr)
        generate(root, config, progress=progress, overwrite=True)
        print(f"borejax: synthetic dataset at {root}", file=sys.stderr)
    return root


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m borejax.data.synthetic",
        description="Render a procedural indoor video dataset in the SC-Depth layout: writes DIR/training/<scene>/ "
        "(RGB pngs, cam.txt, poses.txt, depth/, label/, pseudo_depth/), DIR/training/{train,val}.txt and "
        "DIR/testing/{color,depth}/. Reads nothing. The same arguments give byte-identical files.",
        epilog="example: python -m borejax.data.synthetic --output /tmp/synth --scenes 3 --frames 12 "
        f"--height 128 --width 160 --seed 3. The trainer's built-in set is --scenes {BUILTIN.scenes} "
        f"--val-scenes {BUILTIN.val_scenes} --test-scenes {BUILTIN.test_scenes} --frames {BUILTIN.frames}.",
    )
    d = SyntheticConfig()
    parser.add_argument("--output", required=True, help="dataset folder to create (must not exist unless --overwrite)")
    parser.add_argument("--scenes", type=int, default=d.scenes, help=f"training scenes (default {d.scenes})")
    parser.add_argument("--val-scenes", type=int, default=d.val_scenes, help=f"validation scenes (default {d.val_scenes})")
    parser.add_argument("--test-scenes", type=int, default=d.test_scenes, help=f"held-out scenes in testing/ (default {d.test_scenes})")
    parser.add_argument("--frames", type=int, default=d.frames, help=f"frames per training/validation scene (default {d.frames})")
    parser.add_argument("--test-frames", type=int, default=d.test_frames, help=f"frames per held-out scene (default {d.test_frames})")
    parser.add_argument("--height", type=int, default=d.height, help=f"render height (default {d.height})")
    parser.add_argument("--width", type=int, default=d.width, help=f"render width (default {d.width})")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"random seed (default {d.seed})")
    parser.add_argument("--supersample", type=int, default=d.supersample, help=f"RGB rays per pixel per axis (default {d.supersample})")
    parser.add_argument("--workers", type=int, default=None, help="render processes (default: min(2, CPU count))")
    parser.add_argument("--overwrite", action="store_true", help="replace DIR if it exists")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    config = SyntheticConfig(scenes=args.scenes, val_scenes=args.val_scenes, test_scenes=args.test_scenes,
                             frames=args.frames, test_frames=args.test_frames, height=args.height, width=args.width,
                             seed=args.seed, supersample=args.supersample)
    try:
        out = generate(args.output, config, workers=args.workers, progress=not args.no_progress, overwrite=args.overwrite)
    except DataError as e:
        parser.error(str(e))
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
