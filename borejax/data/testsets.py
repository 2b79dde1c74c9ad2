"""Benchmark test sets: NYUv2 (official labelled .mat, 654 test images), KITTI Eigen split (697
velodyne / 652 "improved" annotated), iBims-1 (.mat files with edges and masks).

Each loader is a sequence of items; `item.load()` returns `{"img": RGB uint8 (H,W,3), "depth":
float32 metres (H,W), 0 = invalid, "name": str}` plus `"edges"` (bool (H,W)) where the dataset
provides GT edges (iBims-1). Depth scale factors are explicit parameters:

- NYUv2 `.mat` depths are metres: `depth_scale=1.0` (stored value / scale).
- KITTI annotated GT pngs: counts / 256 (`depth_scale=256.0`), 0 = no measurement; velodyne GT is
  computed in metres from the raw scans and calibration.
- iBims-1 `.mat` depths are metres: `depth_scale=1.0`.

The lists themselves are the user's: NYUv2's test indices come from the official `splits.mat`
(`testNdxs`, 1-based) or a text file of 1-based indices, one per line; the KITTI Eigen lists (697 or
652 lines) are read from the user's split file, in either of the two common line formats
(`2011_09_26/2011_09_26_drive_0002_sync 0000000069 l` or
`2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png`).
"""

from __future__ import annotations

import dataclasses
import pathlib
import re

import numpy as np

from borejax.data import DataError
from borejax.data import io as dio

NYU_MAT_SCALE = 1.0
KITTI_PNG_SCALE = 256.0
IBIMS_SCALE = 1.0


# ----------------------------------------------------------------------------------------------
# NYUv2 labelled dataset (nyu_depth_v2_labeled.mat, MATLAB v7.3 = HDF5)


def read_index_file(path: str | pathlib.Path, key: str = "testNdxs") -> np.ndarray:
    """0-based indices from NYU's `splits.mat` (key `testNdxs` / `trainNdxs`, 1-based) or a text
    file of 1-based indices (one per line)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: split file not found (expected NYU's splits.mat or a text file of 1-based indices)")
    if path.suffix.lower() == ".mat":
        import scipy.io

        try:
            mat = scipy.io.loadmat(path)
        except (ValueError, NotImplementedError, OSError) as e:
            raise DataError(f"{path}: cannot read splits .mat ({e})") from None
        if key not in mat:
            raise DataError(f"{path}: no {key!r} entry (found {sorted(k for k in mat if not k.startswith('__'))})")
        idx = np.asarray(mat[key]).ravel().astype(np.int64)
    else:
        try:
            idx = np.array([int(v) for v in dio.read_list(path)], np.int64)
        except ValueError:
            raise DataError(f"{path}: expected one 1-based integer index per line") from None
    if idx.size == 0 or idx.min() < 1:
        raise DataError(f"{path}: expected 1-based indices (>= 1), got min {idx.min() if idx.size else 'none'}")
    return idx - 1


@dataclasses.dataclass(frozen=True)
class NYUItem:
    mat: pathlib.Path
    index: int  # 0-based
    depth_scale: float

    @property
    def name(self) -> str:
        return f"nyu_{self.index + 1:04d}"

    def load(self) -> dict:
        import h5py

        with h5py.File(self.mat, "r") as f:
            img = np.asarray(f["images"][self.index])  # stored (3, W, H): MATLAB's column-major order
            depth = np.asarray(f["depths"][self.index])  # (W, H)
        return {"img": np.ascontiguousarray(img.transpose(2, 1, 0)).astype(np.uint8),
                "depth": np.ascontiguousarray(depth.T).astype(np.float32) / np.float32(self.depth_scale),
                "name": self.name}


def nyu_labeled(mat_path: str | pathlib.Path, split_file: str | pathlib.Path, *,
                depth_scale: float = NYU_MAT_SCALE) -> list[NYUItem]:
    """The test images of `nyu_depth_v2_labeled.mat` selected by `split_file` (654 with the official
    splits.mat)."""
    import h5py

    mat_path = pathlib.Path(mat_path)
    if not mat_path.is_file():
        raise DataError(f"{mat_path}: NYUv2 labelled .mat not found")
    try:
        with h5py.File(mat_path, "r") as f:
            for key in ("images", "depths"):
                if key not in f:
                    raise DataError(f"{mat_path}: no {key!r} dataset (expected nyu_depth_v2_labeled.mat)")
            n, shape_i, shape_d = f["images"].shape[0], f["images"].shape, f["depths"].shape
    except OSError as e:
        raise DataError(f"{mat_path}: cannot open as HDF5 / MATLAB v7.3 ({e})") from None
    if len(shape_i) != 4 or shape_i[1] != 3 or len(shape_d) != 3 or shape_d[0] != n or shape_d[1:] != shape_i[2:]:
        raise DataError(f"{mat_path}: expected images (N,3,W,H) and depths (N,W,H), got {shape_i} and {shape_d}")
    idx = read_index_file(split_file)
    if idx.max() >= n:
        raise DataError(f"{split_file}: index {idx.max() + 1} beyond the {n} images of {mat_path}")
    return [NYUItem(mat_path, int(i), depth_scale) for i in idx]


# ----------------------------------------------------------------------------------------------
# KITTI Eigen split


def parse_kitti_split_line(line: str) -> tuple[str, str, int]:
    """(date/drive folder, 10-digit frame id, camera 2 or 3) from a split-file line."""
    parts = line.split()
    m = re.match(r"^(.+?)/image_0([23])/data/(\d+)\.\w+$", parts[0]) if parts else None
    if m:
        return m.group(1), f"{int(m.group(3)):010d}", int(m.group(2))
    if len(parts) in (2, 3) and parts[1].isdigit():
        cam = 2 if len(parts) == 2 or parts[2] == "l" else 3 if parts[2] == "r" else None
        if cam is not None:
            return parts[0], f"{int(parts[1]):010d}", cam
    raise ValueError(line)


def read_calib_file(path: pathlib.Path) -> dict[str, np.ndarray]:
    """KITTI `key: numbers` calibration file (non-numeric entries such as calib_time are skipped)."""
    if not path.is_file():
        raise DataError(f"{path}: KITTI calibration file not found")
    out = {}
    for line in path.read_text().splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.array(value.split(), dtype=np.float64)
        except ValueError:
            continue
    return out


def velodyne_depth(velo_path: pathlib.Path, calib_dir: pathlib.Path, shape: tuple[int, int], cam: int = 2) -> np.ndarray:
    """Sparse GT depth (metres, 0 = none) from a raw velodyne scan, as the Eigen-split evaluation
    defines it: points in front of the sensor projected with P_rect · R_rect · T_velo→cam, pixel
    = round(projection) − 1 (the MATLAB-origin offset the benchmark numbers include), the nearest
    point kept where several land on one pixel."""
    cam2cam = read_calib_file(calib_dir / "calib_cam_to_cam.txt")
    velo2cam = read_calib_file(calib_dir / "calib_velo_to_cam.txt")
    for name, table, key in (("calib_cam_to_cam.txt", cam2cam, "R_rect_00"), ("calib_cam_to_cam.txt", cam2cam, f"P_rect_0{cam}"),
                             ("calib_velo_to_cam.txt", velo2cam, "R"), ("calib_velo_to_cam.txt", velo2cam, "T")):
        if key not in table:
            raise DataError(f"{calib_dir / name}: missing entry {key!r}")
    t_velo = np.eye(4)
    t_velo[:3, :3], t_velo[:3, 3] = velo2cam["R"].reshape(3, 3), velo2cam["T"]
    r_rect = np.eye(4)
    r_rect[:3, :3] = cam2cam["R_rect_00"].reshape(3, 3)
    proj = cam2cam[f"P_rect_0{cam}"].reshape(3, 4) @ r_rect @ t_velo
    if not velo_path.is_file():
        raise DataError(f"{velo_path}: velodyne scan not found")
    raw = np.fromfile(velo_path, dtype=np.float32)
    if raw.size % 4:
        raise DataError(f"{velo_path}: size is not a multiple of 4 float32 (x, y, z, reflectance)")
    pts = raw.reshape(-1, 4).astype(np.float64)
    pts = pts[pts[:, 0] >= 0]
    pts[:, 3] = 1.0
    im = pts @ proj.T
    z = im[:, 2]
    keep = z > 0
    im, z = im[keep], z[keep]
    u = np.round(im[:, 0] / z).astype(np.int64) - 1
    v = np.round(im[:, 1] / z).astype(np.int64) - 1
    h, w = shape
    inside = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    u, v, z = u[inside], v[inside], z[inside]
    depth = np.full(h * w, np.inf)
    np.minimum.at(depth, v * w + u, z)
    depth[np.isinf(depth)] = 0.0
    return depth.reshape(h, w).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class KittiItem:
    image: pathlib.Path
    name: str
    gt_png: pathlib.Path | None  # annotated GT (improved split), else velodyne
    velo: pathlib.Path | None
    calib_dir: pathlib.Path | None
    cam: int
    depth_scale: float

    def load(self) -> dict:
        img = dio.read_image(self.image)
        if self.gt_png is not None:
            depth = dio.read_depth(self.gt_png, self.depth_scale)
        else:
            depth = velodyne_depth(self.velo, self.calib_dir, img.shape[:2], self.cam)
        return {"img": img, "depth": depth, "name": self.name}


def kitti_eigen(data_root: str | pathlib.Path, split_file: str | pathlib.Path, *,
                gt_root: str | pathlib.Path | None = None, depth_scale: float = KITTI_PNG_SCALE) -> list[KittiItem]:
    """KITTI Eigen test items from the user's split file. Without `gt_root`: velodyne GT from the raw
    data (the 697-image Eigen protocol). With `gt_root` (the data_depth_annotated folder): the
    annotated GT pngs `<gt_root>/[train|val/]<drive>/proj_depth/groundtruth/image_0X/<frame>.png`
    (the 652-image improved protocol)."""
    data_root = pathlib.Path(data_root)
    lines = dio.read_list(split_file)
    if not lines:
        raise DataError(f"{split_file}: split file is empty")
    items = []
    for lineno, line in enumerate(lines, 1):
        try:
            drive, frame, cam = parse_kitti_split_line(line)
        except ValueError:
            raise DataError(f"{split_file}:{lineno}: cannot parse {line!r} (expected '<date>/<drive> <frame> l|r' "
                            "or '<date>/<drive>/image_02/data/<frame>.png')") from None
        folder = data_root / drive / f"image_0{cam}" / "data"
        image = next((folder / f"{frame}{ext}" for ext in (".png", ".jpg") if (folder / f"{frame}{ext}").is_file()), None)
        if image is None:
            raise DataError(f"{folder / (frame + '.png')}: image for {split_file}:{lineno} not found (.png or .jpg)")
        name = f"{drive.replace('/', '_')}_{frame}_{cam}"
        if gt_root is not None:
            drive_name = pathlib.PurePosixPath(drive).name
            rel = pathlib.Path(drive_name) / "proj_depth" / "groundtruth" / f"image_0{cam}" / f"{frame}.png"
            candidates = [pathlib.Path(gt_root) / sub / rel for sub in ("", "train", "val")]
            gt = next((c for c in candidates if c.is_file()), None)
            if gt is None:
                raise DataError(f"{candidates[0]}: annotated GT for {split_file}:{lineno} not found "
                                "(also looked under train/ and val/)")
            items.append(KittiItem(image, name, gt, None, None, cam, depth_scale))
        else:
            velo = data_root / drive / "velodyne_points" / "data" / f"{frame}.bin"
            if not velo.is_file():
                raise DataError(f"{velo}: velodyne scan for {split_file}:{lineno} not found")
            calib_dir = data_root / pathlib.PurePosixPath(drive).parent
            items.append(KittiItem(image, name, None, velo, calib_dir, cam, depth_scale))
    return items


# ----------------------------------------------------------------------------------------------
# iBims-1


def _mat_field(data, key: str, path: pathlib.Path):
    try:
        if isinstance(data, dict):
            return np.asarray(data[key])
        return np.asarray(data[key][0][0])  # MATLAB struct loaded by scipy: 1x1 structured array
    except (KeyError, ValueError, IndexError):
        raise DataError(f"{path}: no field {key!r} in the iBims-1 data struct") from None


@dataclasses.dataclass(frozen=True)
class IBimsItem:
    mat: pathlib.Path
    name: str
    depth_scale: float

    def load(self) -> dict:
        import scipy.io

        try:
            mat = scipy.io.loadmat(self.mat)
        except (ValueError, NotImplementedError, OSError) as e:
            raise DataError(f"{self.mat}: cannot read iBims-1 .mat ({e})") from None
        data = mat["data"] if "data" in mat else {k: v for k, v in mat.items() if not k.startswith("__")}
        rgb = _mat_field(data, "rgb", self.mat).astype(np.uint8)
        depth = _mat_field(data, "depth", self.mat).astype(np.float32) / np.float32(self.depth_scale)
        edges = _mat_field(data, "edges", self.mat).astype(bool)
        # The masks are 1 where the depth is usable (mask_invalid is named for what it removes).
        valid = np.ones(depth.shape, bool)
        for key in ("mask_invalid", "mask_transp"):
            valid &= _mat_field(data, key, self.mat).astype(bool)
        depth = np.where(valid & np.isfinite(depth), depth, 0.0).astype(np.float32)
        if rgb.shape[:2] != depth.shape or edges.shape != depth.shape:
            raise DataError(f"{self.mat}: rgb {rgb.shape}, depth {depth.shape}, edges {edges.shape} do not match")
        return {"img": rgb, "depth": depth, "edges": edges, "name": self.name,
                "K": _mat_field(data, "calib", self.mat).astype(np.float64)}


def ibims(root: str | pathlib.Path, *, image_list: str = "imagelist.txt", depth_scale: float = IBIMS_SCALE) -> list[IBimsItem]:
    """iBims-1 core set: `root/imagelist.txt` names, each `root/<name>.mat` holding a `data` struct
    with rgb, depth, edges, calib, mask_invalid, mask_transp (and more)."""
    root = pathlib.Path(root)
    items = []
    for name in dio.read_list(root / image_list):
        stem = name[:-4] if name.endswith(".mat") else name
        path = root / f"{stem}.mat"
        if not path.is_file():
            raise DataError(f"{path}: listed in {root / image_list} but not found")
        items.append(IBimsItem(path, stem, depth_scale))
    if not items:
        raise DataError(f"{root / image_list}: empty image list")
    return items
