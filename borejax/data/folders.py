"""The SC-Depth folder layout: training scenes, their frame windows, validation and test GT.

Layout (what NYUv2 / KITTI users of SC-Depth already have, and what `borejax.data.synthetic` and
`tools/video_to_dataset.py` write)::

    root/training/train.txt, val.txt     scene folder names, one per line
    root/training/<scene>/*.jpg|*.png    frames; temporal order = sorted file names
    root/training/<scene>/cam.txt        3x3 K (9 numbers) at the stored image resolution
    root/training/<scene>/frame_index.txt   optional: integer indices into the sorted frames, one per
                                         line, selecting (and ordering) the frames to use
    root/training/<scene>/<pseudo_dir>/<stem>.png|.npy   pseudo depth, one per frame (same stems);
                                         optional <pseudo_dir>/scale.txt with "<file> <scale>" lines
    root/training/<scene>/label/<stem>.png   optional semantic labels (uint8, 255 = ignore)
    root/training/<scene>/depth/<stem>.png|.npy   validation GT: png counts / depth_scale
                                         (NYU 5000, KITTI sparse 256 with 0 = invalid), npy in metres
    root/testing/color/*.jpg|*.png, root/testing/depth/<stem>.png|.npy   test images and GT

A sample is the target frame t with references t-k, t+k (`frame_k` = k; more references with
`num_refs` = 2m: t-mk .. t+mk). Every mistake a user can make in this layout raises `DataError`
naming the file and what was expected.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from borejax.data import DataError
from borejax.data import io as dio

PSEUDO_DIR = "pseudo_depth"  # SC-DepthV3's own downloads call it "leres_depth"
LABEL_DIR = "label"
DEPTH_DIR = "depth"
NYU_PNG_SCALE = 5000.0  # uint16 / 5000 -> metres
KITTI_PNG_SCALE = 256.0  # uint16 / 256 -> metres, 0 = no measurement
PSEUDO_PNG_UNIT = 1e-3  # pseudo-depth png counts -> its (scale-free) unit when there is no scale.txt
DEPTH_EXTENSIONS = (".png", ".npy")


@dataclasses.dataclass(frozen=True)
class SceneData:
    """One training scene: frames in temporal order and the per-frame side files."""

    name: str
    folder: pathlib.Path
    frames: tuple[pathlib.Path, ...]
    K: np.ndarray  # (3, 3) at the stored resolution
    pseudo: tuple[pathlib.Path, ...] | None = None
    pseudo_scale: tuple[float, ...] | None = None
    labels: tuple[pathlib.Path, ...] | None = None
    depth: tuple[pathlib.Path, ...] | None = None


def read_scene_list(root: str | pathlib.Path, split: str) -> list[str]:
    """Scene names of `root/training/<split>.txt`."""
    path = pathlib.Path(root) / "training" / f"{split}.txt"
    if not path.is_file():
        raise DataError(f"{path}: scene list not found (expected one scene folder name per line)")
    names = dio.read_list(path)
    if not names:
        raise DataError(f"{path}: scene list is empty (expected one scene folder name per line)")
    return names


def _matched_files(folder: pathlib.Path, frames: list[pathlib.Path], exts: tuple[str, ...], what: str,
                   n_all: int) -> list[pathlib.Path]:
    """Per-frame side files in `folder`, matched to the frames by stem, one per frame."""
    if not folder.is_dir():
        raise DataError(f"{folder}: {what} folder not found (expected one file per frame, same names as the frames)")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts)
    if len(files) != n_all:
        raise DataError(f"{folder}: {len(files)} {what} files for {n_all} frames (expected one per frame, same names)")
    by_stem = {p.stem: p for p in files}
    missing = [f.name for f in frames if f.stem not in by_stem]
    if missing:
        raise DataError(f"{folder}: no {what} file for frame(s) {missing[:5]} (expected <frame name>{exts[0]})")
    return [by_stem[f.stem] for f in frames]


def _read_scale_file(path: pathlib.Path, files: list[pathlib.Path]) -> tuple[float, ...]:
    table = {}
    for lineno, line in enumerate(dio.read_list(path), 1):
        parts = line.split()
        try:
            if len(parts) != 2:
                raise ValueError
            table[parts[0]] = float(parts[1])
        except ValueError:
            raise DataError(f"{path}:{lineno}: expected '<file name> <scale>', got {line!r}") from None
    missing = [f.name for f in files if f.name not in table]
    if missing:
        raise DataError(f"{path}: no scale for {missing[:5]} (expected a '<file name> <scale>' line per file)")
    return tuple(table[f.name] for f in files)


def load_scene(folder: str | pathlib.Path, *, pseudo_dir: str | None = PSEUDO_DIR, label_dir: str | None = None,
               with_depth: bool = False, min_frames: int = 1) -> SceneData:
    """Read one scene folder (file lists and K; images are read later, when a sample needs them)."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: scene folder not found (listed in train.txt / val.txt?)")
    all_frames = dio.list_images(folder)
    if not all_frames:
        raise DataError(f"{folder}: no images found (expected *.jpg or *.png frames)")
    K = dio.read_intrinsics(folder / "cam.txt")
    frames = all_frames
    index_file = folder / "frame_index.txt"
    if index_file.is_file():
        try:
            index = [int(v) for v in dio.read_list(index_file)]
        except ValueError:
            raise DataError(f"{index_file}: expected one integer frame index per line") from None
        bad = [i for i in index if not 0 <= i < len(all_frames)]
        if bad:
            raise DataError(f"{index_file}: indices {bad[:5]} outside 0..{len(all_frames) - 1} ({len(all_frames)} frames)")
        frames = [all_frames[i] for i in index]
    if len(frames) < min_frames:
        raise DataError(f"{folder}: {len(frames)} frames, but a sample needs at least {min_frames} "
                        "(the frame window t-k..t+k); lower frame_k/num_refs or remove the scene from the list")
    n_all = len(all_frames)
    pseudo = scale = labels = depth = None
    if pseudo_dir is not None:
        pseudo = _matched_files(folder / pseudo_dir, frames, DEPTH_EXTENSIONS, "pseudo-depth", n_all)
        scale_file = folder / pseudo_dir / "scale.txt"
        if scale_file.is_file():
            scale = _read_scale_file(scale_file, pseudo)
    if label_dir is not None:
        labels = _matched_files(folder / label_dir, frames, (".png",), "label", n_all)
    if with_depth:
        depth = _matched_files(folder / DEPTH_DIR, frames, DEPTH_EXTENSIONS, "GT depth", n_all)
    return SceneData(folder.name, folder, tuple(frames), K, None if pseudo is None else tuple(pseudo), scale,
                     None if labels is None else tuple(labels), None if depth is None else tuple(depth))


def reference_offsets(frame_k: int, num_refs: int) -> tuple[int, ...]:
    """Frame offsets of the references: (-k, +k) for 2 refs, (-2k, -k, +k, +2k) for 4, (-k,) for 1."""
    if frame_k < 1:
        raise DataError(f"frame_k must be >= 1, got {frame_k}")
    if num_refs == 1:
        return (-frame_k,)
    if num_refs < 1 or num_refs % 2:
        raise DataError(f"num_refs must be 1 or an even number, got {num_refs}")
    m = num_refs // 2
    return tuple(frame_k * i for i in range(-m, 0)) + tuple(frame_k * i for i in range(1, m + 1))


def training_scenes(root: str | pathlib.Path, split: str = "train", *, frame_k: int = 1, num_refs: int = 2,
                    pseudo_dir: str | None = PSEUDO_DIR, label_dir: str | None = None) -> list[SceneData]:
    """All scenes of `root/training/<split>.txt`, checked for a full frame window."""
    offsets = reference_offsets(frame_k, num_refs)
    window = max(max(offsets), 0) - min(min(offsets), 0) + 1
    root = pathlib.Path(root)
    return [load_scene(root / "training" / name, pseudo_dir=pseudo_dir, label_dir=label_dir, min_frames=window)
            for name in read_scene_list(root, split)]


def frame_samples(scenes: list[SceneData], frame_k: int = 1, num_refs: int = 2) -> np.ndarray:
    """(N, 2 + R) int64 rows (scene index, target frame, reference frames...) of every full window."""
    offsets = np.asarray(reference_offsets(frame_k, num_refs))
    lo, hi = -min(offsets.min(), 0), max(offsets.max(), 0)
    rows = []
    for s, scene in enumerate(scenes):
        t = np.arange(lo, len(scene.frames) - hi)
        rows.append(np.column_stack([np.full(len(t), s), t, t[:, None] + offsets[None, :]]))
    return np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 2 + len(offsets)), np.int64)


def read_pseudo_depth(scene: SceneData, frame: int) -> np.ndarray:
    """Pseudo depth of one frame (float32, H x W, its own scale; 0 = invalid)."""
    path = scene.pseudo[frame]
    if path.suffix.lower() == ".npy":
        return dio.read_depth(path, 1.0)
    counts = dio.read_png_raw(path).astype(np.float32)
    unit = scene.pseudo_scale[frame] if scene.pseudo_scale is not None else PSEUDO_PNG_UNIT
    return counts * np.float32(unit)


def read_label(scene: SceneData, frame: int) -> np.ndarray:
    return dio.read_png_raw(scene.labels[frame])


@dataclasses.dataclass(frozen=True)
class EvalItem:
    """One evaluation image and its GT depth file."""

    name: str
    image: pathlib.Path
    depth: pathlib.Path
    depth_scale: float

    def load(self) -> dict:
        return {"img": dio.read_image(self.image), "depth": dio.read_depth(self.depth, self.depth_scale), "name": self.name}


def validation_items(root: str | pathlib.Path, *, depth_scale: float = NYU_PNG_SCALE, split: str = "val") -> list[EvalItem]:
    """Every frame of the scenes in `val.txt` with its `depth/` GT (png / depth_scale, npy metres)."""
    root = pathlib.Path(root)
    items = []
    for name in read_scene_list(root, split):
        scene = load_scene(root / "training" / name, pseudo_dir=None, with_depth=True)
        items += [EvalItem(f"{name}/{f.stem}", f, d, depth_scale) for f, d in zip(scene.frames, scene.depth)]
    return items


def test_items(root: str | pathlib.Path, *, depth_scale: float = NYU_PNG_SCALE) -> list[EvalItem]:
    """`root/testing/color/*` paired by file stem with `root/testing/depth/*` (png / depth_scale, npy metres)."""
    root = pathlib.Path(root) / "testing"
    colors = dio.list_images(root / "color")
    if not colors:
        raise DataError(f"{root / 'color'}: no images found (expected *.jpg or *.png)")
    depth = _matched_files(root / "depth", colors, DEPTH_EXTENSIONS, "GT depth", len(colors))
    return [EvalItem(c.stem, c, d, depth_scale) for c, d in zip(colors, depth)]
