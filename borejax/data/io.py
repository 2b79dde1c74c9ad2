"""File helpers shared by the data modules and tools: image / depth / intrinsics readers that fail
with a `DataError` naming the file, and writers that go through a temporary name and a rename so
nothing is ever left half-written."""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
import tempfile
from typing import Any, Iterator, Sequence

import cv2
import numpy as np

from borejax.data import DataError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")
# Fixed zlib level: same array -> same bytes, which the byte-identical synthetic output relies on.
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 3]

PathLike = str | os.PathLike


def list_images(folder: PathLike) -> list[pathlib.Path]:
    """Image files (jpg/jpeg/png) directly inside `folder`, sorted by name."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: expected a folder of images, but it does not exist")
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


def read_image(path: PathLike) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3); grey images are expanded to 3 channels."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"{path}: cannot decode image (expected a readable png or jpg)")
    if img.dtype == np.uint16:
        img = (img // 257).astype(np.uint8)
    if img.dtype != np.uint8:
        raise DataError(f"{path}: expected an 8-bit image, got dtype {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    if img.shape[2] != 3:
        raise DataError(f"{path}: expected 1, 3 or 4 channels, got {img.shape[2]}")
    return np.ascontiguousarray(img[:, :, ::-1])


def read_png_raw(path: PathLike) -> np.ndarray:
    """A single-channel 8- or 16-bit png as its stored integers (H, W)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise DataError(f"{path}: cannot decode png")
    if arr.ndim != 2 or arr.dtype not in (np.uint8, np.uint16):
        raise DataError(
            f"{path}: expected a single-channel 8/16-bit png, got shape {arr.shape} dtype {arr.dtype}"
        )
    return arr


def read_depth(path: PathLike, png_scale: float) -> np.ndarray:
    """A depth map in metres (float32, 0 = invalid): `.png` counts divided by `png_scale`
    (5000 for NYU, 256 for KITTI), `.npy` taken as metres."""
    path = pathlib.Path(path)
    if path.suffix.lower() == ".npy":
        if not path.is_file():
            raise DataError(f"{path}: depth file not found")
        try:
            depth = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise DataError(f"{path}: cannot read .npy depth ({e})") from None
        depth = np.squeeze(depth)
        if depth.ndim != 2:
            raise DataError(f"{path}: expected a (H, W) depth array, got shape {depth.shape}")
        depth = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        return np.maximum(depth, 0.0)
    return read_png_raw(path).astype(np.float32) / np.float32(png_scale)


def read_intrinsics(path: PathLike) -> np.ndarray:
    """A 3x3 camera matrix K from a text file of 9 numbers (float64)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: camera intrinsics file not found (expected a 3x3 K as 9 numbers)")
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise DataError(f"{path}: expected a 3x3 K of numbers, found non-numeric text") from None
    if values.size != 9:
        raise DataError(f"{path}: expected a 3x3 K (9 numbers), got {values.size} numbers")
    K = values.reshape(3, 3)
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0:
        raise DataError(f"{path}: expected K = [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")
    return K


def format_matrix(rows: np.ndarray) -> str:
    """Text of a 2-D array, one row per line, fixed %.9g formatting (deterministic bytes)."""
    rows = np.atleast_2d(np.asarray(rows, dtype=np.float64))
    return "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in rows)


def write_json(path: PathLike, obj: Any, *, sort_keys: bool = False) -> None:
    """Write ``obj`` as indented JSON (and a final newline) through a temporary file and a rename."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=sort_keys) + "\n")


def umask_mode(directory: bool = False) -> int:
    """The mode ``open`` / ``mkdir`` give under this process's umask. ``mkstemp`` and ``mkdtemp``
    make 0600 / 0700, so a file written through them and renamed would be unreadable by other
    users (a service on the board, a container) where a plainly written one is not."""
    mask = 0o022
    with contextlib.suppress(OSError, ValueError, StopIteration):  # Linux ≥ 4.7 reports it without changing it
        line = next(x for x in pathlib.Path("/proc/self/status").read_text().splitlines() if x.startswith("Umask:"))
        mask = int(line.split()[1], 8)
    return (0o777 if directory else 0o666) & ~mask


def _write_bytes(path: pathlib.Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, umask_mode())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path: PathLike, text: str) -> None:
    """Write text through a temporary file and a rename."""
    _write_bytes(pathlib.Path(path), text.encode("utf-8"))


def encode_png(array: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", array, PNG_PARAMS)
    if not ok:
        raise DataError(f"could not encode png of shape {array.shape} dtype {array.dtype}")
    return buf.tobytes()


def write_png(path: PathLike, array: np.ndarray, rgb: bool = False) -> None:
    """Write a uint8/uint16 array as png (through a temporary name); `rgb=True` swaps to BGR."""
    if rgb:
        array = np.ascontiguousarray(array[:, :, ::-1])
    _write_bytes(pathlib.Path(path), encode_png(array))


def write_image(path: PathLike, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB uint8 image as png or jpg (by suffix), through a temporary name."""
    path = pathlib.Path(path)
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    if path.suffix.lower() in (".jpg", ".jpeg"):
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise DataError(f"{path}: could not encode jpg")
        _write_bytes(path, buf.tobytes())
    else:
        _write_bytes(path, encode_png(bgr))


@contextlib.contextmanager
def atomic_directory(final: PathLike, overwrite: bool = False) -> Iterator[pathlib.Path]:
    """Yield a temporary sibling folder of `final`; on success rename it to `final` (replacing an
    existing one only with `overwrite`), on failure delete it."""
    final = pathlib.Path(final)
    if final.exists() and not overwrite:
        raise DataError(f"{final}: output already exists (choose a new path or allow overwriting)")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
    try:
        os.chmod(tmp, umask_mode(directory=True))
        yield tmp
        if final.exists():
            old = final.with_name(f".{final.name}.old-{os.getpid()}")
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def read_list(path: PathLike) -> list[str]:
    """Non-empty, stripped lines of a text file (scene lists, split files)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: list file not found")
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def stems(paths: Sequence[pathlib.Path]) -> list[str]:
    return [p.stem for p in paths]
