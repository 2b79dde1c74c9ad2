"""Depth from images, a folder of images or a video, with a trained (or converted) DepthNet.

Example::

    python -m borejax.infer --checkpoint runs/nyu --input frames/ --output out/ --batch-size 4 \\
        --ply --intrinsics frames/cam.txt

Reads: a borejax checkpoint (``borejax.checkpoint.save_variables`` output, a training workdir, or
``tools/convert_checkpoint.py`` output) and an image (png/jpg), a folder of them, or a video file
(mp4/avi/mov/mkv/webm/m4v; read with OpenCV).

Writes into ``--output`` (default: ``<input>_depth`` beside the input), for a video ``CLIP.mp4``:

- ``CLIP_depth.mp4``: the colour-mapped inverse depth (near = bright) at the input's size and frame
  rate (MPEG-4, OpenCV's ``mp4v``); with ``--side-by-side`` the input frame on its left.
- with ``--npy``: ``CLIP_depth.npy``, float32 (frames, H, W) depth, one file.
- with ``--frames``: the per-frame files below too (frames are named ``CLIP_<index, 6 digits>``).

and per image ``NAME`` (of an image or a folder):

- ``NAME_depth.npy``: float32 (H, W) depth at the input's size, in the network's units (metres for
  a model trained with metric supervision; for self-supervised models an unknown scale per scene).
- ``NAME_depth.png``: 16-bit png, ``round(depth · --png-scale)`` (default 1000: millimetres, so
  65.535 m at most; larger depths saturate at 65535). Reading back: ``png / 1000`` metres.
- ``NAME_color.png``: colour-mapped inverse depth (near = bright), 8-bit RGB.
- with ``--ply``: ``NAME.ply``, a binary point cloud coloured by the image, back-projected with K
  from ``--intrinsics`` (a 3x3 K at the input resolution) or from ``--fov`` (horizontal field of
  view in degrees, principal point at the centre).

Images are resized to the network size (``--height`` x ``--width``, multiples of 32) and the depth
is resized back. With ``--crop`` each image is first cut to its largest centred window of the
network's aspect ratio, as ``tools/video_to_dataset.py --crop`` cuts training frames (a model
trained on those then sees the same undistorted pixels); the outputs cover that window, and the
K of ``--ply`` is cropped with it. All outputs appear at once at the end (written in a hidden
staging folder, then moved), so a failure leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import pathlib
import shutil
import sys
import tempfile
from typing import Any, Iterator, Sequence

import numpy as np

from borejax import input_size
# The checkpoint side lives in the library (borejax.predict); this command line uses it.
from borejax.predict import DEFAULT_HEIGHT, DEFAULT_WIDTH, UserError, depth_forward, load_depthnet
from borejax_deploy.estimator import backproject
from borejax_deploy.prepare import crop_intrinsics, input_box, network_input, resize_back

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
PNG_SCALE = 1000.0  # 16-bit depth png counts per metre (millimetres)

__all__ = [
    "UserError",
    "load_depthnet",
    "depth_forward",
    "input_box",
    "network_input",
    "make_predictor",
    "depth_to_png16",
    "intrinsics_from_fov",
    "backproject",
    "write_ply",
    "iter_frames",
    "run_inference",
    "main",
]


# ----------------------------------------------------------------------------------------------
# model


def make_predictor(model: Any, variables: Any):
    """``predict(images (B, H, W, 3) float32 in [0, 1]) -> depth (B, H, W) numpy``."""
    import jax

    params = jax.device_put(variables)
    forward = depth_forward()

    def predict(images: np.ndarray) -> np.ndarray:
        return np.asarray(forward(model, params, np.asarray(images, np.float32)))[..., 0]

    return predict


# ----------------------------------------------------------------------------------------------
# outputs


def depth_to_png16(depth: np.ndarray, scale: float = PNG_SCALE) -> np.ndarray:
    """uint16 counts ``round(depth · scale)``, saturated to [0, 65535]; non-finite → 0."""
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * scale), 0, 65535).astype(np.uint16)


def intrinsics_from_fov(fov_deg: float, height: int, width: int) -> np.ndarray:
    """K for a horizontal field of view (degrees), square pixels, principal point at the centre."""
    if not 0.0 < fov_deg < 180.0:
        raise UserError(f"--fov {fov_deg}: expected a horizontal field of view in degrees in (0, 180)")
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    # Pixel centres at integer coordinates: the image centre is at ((W-1)/2, (H-1)/2).
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def write_ply(path: pathlib.Path, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY of N points (float32 x, y, z) with uchar RGB colours."""
    pts = points.reshape(-1, 3)
    col = colors.reshape(-1, 3)
    keep = np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0)
    pts, col = pts[keep], col[keep]
    rec = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by borejax.infer\n"
              f"element vertex {len(rec)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


# ----------------------------------------------------------------------------------------------
# inputs


def _is_video(path: pathlib.Path) -> bool:
    return path.suffix.lower() in VIDEO_EXTENSIONS


def count_frames(path: pathlib.Path) -> int | None:
    """Number of images (or video frames, as the container reports it; None if unknown)."""
    from borejax.data import io

    if path.is_dir():
        return len(io.list_images(path))
    if _is_video(path):
        import cv2

        cap = cv2.VideoCapture(str(path))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
        cap.release()
        return n or None
    return 1


def iter_frames(path: str | os.PathLike) -> Iterator[tuple[str, np.ndarray]]:
    """(name, RGB uint8 image) for an image file, each image of a folder, or each video frame."""
    import cv2

    from borejax.data import DataError, io

    path = pathlib.Path(path)
    if not path.exists():
        raise UserError(f"--input {path}: no such file or folder")
    try:
        if path.is_dir():
            files = io.list_images(path)
            if not files:
                raise UserError(f"--input {path}: folder holds no png/jpg images")
            for f in files:
                yield f.stem, io.read_image(f)
        elif _is_video(path):
            cap = cv2.VideoCapture(str(path))
            if not cap.isOpened():
                raise UserError(f"--input {path}: cannot open the video (OpenCV could not decode it)")
            k = 0
            try:
                while True:
                    ok, bgr = cap.read()
                    if not ok:
                        break
                    yield f"{path.stem}_{k:06d}", np.ascontiguousarray(bgr[:, :, ::-1])
                    k += 1
            finally:
                cap.release()
            if k == 0:
                raise UserError(f"--input {path}: the video has no readable frame")
        elif path.suffix.lower() in io.IMAGE_EXTENSIONS:
            yield path.stem, io.read_image(path)
        else:
            raise UserError(f"--input {path}: expected a png/jpg image, a folder of them or a video "
                            f"({', '.join(VIDEO_EXTENSIONS)})")
    except DataError as exc:
        raise UserError(f"--input: {exc}") from None


def _imwrite(path: pathlib.Path, array: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), np.ascontiguousarray(array)):
        raise UserError(f"cannot write {path}")


def _batches(frames: Iterator[tuple[str, np.ndarray]], size: int) -> Iterator[list[tuple[str, np.ndarray]]]:
    batch: list[tuple[str, np.ndarray]] = []
    for item in frames:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


# ----------------------------------------------------------------------------------------------
# driver


@contextlib.contextmanager
def _staging(output: pathlib.Path) -> Iterator[pathlib.Path]:
    """A hidden folder inside ``output``; its files move into ``output`` only on success."""
    created = not output.exists()
    output.mkdir(parents=True, exist_ok=True)
    stage = pathlib.Path(tempfile.mkdtemp(prefix=".infer-", suffix=".partial", dir=output))
    ok = False
    try:
        yield stage
        for f in sorted(stage.iterdir()):
            os.replace(f, output / f.name)
        ok = True
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        if created and not ok:
            with contextlib.suppress(OSError):
                output.rmdir()  # only if empty: a folder this run made and filled with nothing


def run_inference(
    predict,
    input_path: str | os.PathLike,
    output: str | os.PathLike,
    *,
    height: int,
    width: int,
    batch_size: int = 1,
    ply: bool = False,
    K: np.ndarray | None = None,
    fov: float | None = None,
    png_scale: float = PNG_SCALE,
    cmap: str = "magma",
    crop: bool = False,
    progress: bool = True,
    frames: bool | None = None,
    side_by_side: bool = False,
    npy: bool = False,
) -> list[str]:
    """Predict depth for every frame of ``input_path`` and write the outputs (see module doc).

    ``predict`` maps (B, height, width, 3) float32 [0, 1] → (B, height, width) depth (e.g.
    :func:`make_predictor`). Every batch is padded to ``batch_size`` so the model compiles once.
    ``crop``: each frame is cut to its centred window of the network's aspect ratio first (the
    outputs then have the window's size). A video gives one ``_depth.mp4`` (``side_by_side``: with
    the input) and with ``npy`` one ``_depth.npy`` stack; ``frames`` (default: True for images,
    False for a video) writes the per-frame files. Returns the names of the processed frames.
    """
    from tqdm import tqdm

    from borejax import viz

    output = pathlib.Path(output)
    source = pathlib.Path(input_path)
    video = _is_video(source)
    if npy and not video:
        raise UserError("--npy stacks a video's depth maps: give a video as --input (images get one .npy each)")
    if side_by_side and not video:
        raise UserError("--side-by-side is for a video's depth video: give a video as --input")
    frames = (not video) if frames is None else frames
    names: list[str] = []
    total = count_frames(source) if source.exists() else None
    with _staging(output) as stage, contextlib.ExitStack() as outputs, \
            tqdm(total=total, unit="frame", desc="depth", disable=not progress) as bar:
        clip = _DepthVideo(stage, source, side_by_side, npy, cmap) if video else None
        if clip is not None:
            outputs.callback(clip.close)
        for batch in _batches(iter_frames(input_path), batch_size):
            net_in = np.zeros((batch_size, height, width, 3), np.float32)
            boxes = [input_box(img, height, width, crop) for _, img in batch]
            for k, (_, full) in enumerate(batch):
                net_in[k] = network_input(full, height, width, crop)
            depth_net = predict(net_in)
            for k, (name, full) in enumerate(batch):
                y0, x0, h, w = boxes[k]
                img = full[y0:y0 + h, x0:x0 + w]
                depth = resize_back(depth_net[k], boxes[k])
                if clip is not None:
                    clip.add(img, depth)
                if frames:
                    np.save(stage / f"{name}_depth.npy", depth.astype(np.float32))
                    _imwrite(stage / f"{name}_depth.png", depth_to_png16(depth, png_scale))
                    color_rgb = viz.colorize(depth, cmap=cmap, invert=True)
                    _imwrite(stage / f"{name}_color.png", color_rgb[:, :, ::-1])  # cv2 writes BGR
                if ply:
                    K_img = K if K is not None else intrinsics_from_fov(fov, *full.shape[:2])
                    K_img = crop_intrinsics(K_img, x0, y0)  # K of the window
                    write_ply(stage / f"{name}.ply", backproject(depth, K_img), img)
                names.append(name)
            bar.update(len(batch))
        if clip is not None:
            clip.finish()
    return names


class _DepthVideo:
    """A video's outputs, written frame by frame into the staging folder: the colour-mapped depth
    video and, when asked, the float32 stack (streamed to disk, its .npy header written last, so a
    long clip never sits in memory)."""

    def __init__(self, stage: pathlib.Path, source: pathlib.Path, side_by_side: bool, npy: bool, cmap: str):
        import cv2

        cap = cv2.VideoCapture(str(source))
        fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
        cap.release()
        self.fps = fps if 0 < fps < 1000 else 30.0  # some containers report 0 or nonsense
        self.path = stage / f"{source.stem}_depth.mp4"
        self.npy_path = stage / f"{source.stem}_depth.npy" if npy else None
        self.side_by_side, self.cmap = side_by_side, cmap
        self.writer = self.raw = None
        self.shape: tuple[int, int] | None = None
        self.count = 0
        self.range: tuple[float, float] | None = None

    def _colour_range(self, depth: np.ndarray) -> tuple[float, float]:
        """The 2nd-98th percentile of inverse depth, smoothed over frames so the colours of a
        scene do not flicker with each frame's own range."""
        inv = 1.0 / depth[np.isfinite(depth) & (depth > 0)]
        if inv.size == 0:
            return self.range or (0.0, 1.0)
        lo, hi = (float(v) for v in np.percentile(inv, [2.0, 98.0]))
        if self.range is not None:
            lo, hi = 0.9 * self.range[0] + 0.1 * lo, 0.9 * self.range[1] + 0.1 * hi
        self.range = (lo, hi)
        return lo, hi

    def add(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        import cv2

        from borejax import viz

        h, w = depth.shape
        if self.writer is None:
            self.shape = (h, w)
            size = (2 * w if self.side_by_side else w, h)
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, size)
            if not self.writer.isOpened():
                raise UserError(f"cannot write {self.path.name}: OpenCV has no MPEG-4 (mp4v) encoder here")
            if self.npy_path is not None:
                self.raw = open(self.npy_path.with_suffix(".raw"), "wb")
        lo, hi = self._colour_range(depth)
        colour = viz.colorize(depth, vmin=lo, vmax=hi, cmap=self.cmap, invert=True)
        frame = np.concatenate([rgb, colour], axis=1) if self.side_by_side else colour
        self.writer.write(np.ascontiguousarray(frame[:, :, ::-1]))  # cv2 writes BGR
        if self.raw is not None:
            self.raw.write(np.ascontiguousarray(depth, np.float32).tobytes())
        self.count += 1

    def finish(self) -> None:
        """Closes the video and turns the streamed depth into CLIP_depth.npy."""
        self.close()
        if self.npy_path is not None and self.count:
            raw = self.npy_path.with_suffix(".raw")
            header = {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)), "fortran_order": False,
                      "shape": (self.count, *self.shape)}
            with open(self.npy_path, "wb") as out, open(raw, "rb") as src:
                np.lib.format.write_array_header_1_0(out, header)
                shutil.copyfileobj(src, out, 1 << 24)
            raw.unlink()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None
        if self.raw is not None:
            self.raw.close()
            self.raw = None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m borejax.infer",
        description="Predict depth with a borejax DepthNet for an image, a folder of images or a "
                    "video. Reads a checkpoint and the input; writes per image NAME_depth.npy (float32 "
                    "depth), NAME_depth.png (16-bit, depth x --png-scale), NAME_color.png (colour-mapped "
                    "inverse depth, RGB) and with --ply NAME.ply (coloured point cloud); for a video "
                    "CLIP.mp4 one CLIP_depth.mp4 (colour-mapped depth), with --npy one CLIP_depth.npy "
                    "and with --frames the per-frame files too.",
        epilog="example: python -m borejax.infer --checkpoint runs/nyu --input img.jpg --ply --fov 60",
    )
    p.add_argument("--checkpoint", required=True, help="borejax checkpoint folder or training workdir")
    p.add_argument("--input", required=True, help="image (png/jpg), folder of images, or video file")
    p.add_argument("--output", help="output folder (default: <input>_depth beside the input)")
    p.add_argument("--height", type=int, help=f"network input height, multiple of 32 (default: checkpoint's, else {DEFAULT_HEIGHT})")
    p.add_argument("--width", type=int, help=f"network input width, multiple of 32 (default: checkpoint's, else {DEFAULT_WIDTH})")
    p.add_argument("--crop", action="store_true",
                   help="centre-crop each image to the network's aspect ratio before resizing, as "
                        "tools/video_to_dataset.py --crop does (the outputs cover the cropped window)")
    p.add_argument("--batch-size", type=int, default=1, help="images per forward pass (default 1)")
    p.add_argument("--png-scale", type=float, default=PNG_SCALE,
                   help="16-bit png counts per depth unit (default 1000: millimetres)")
    p.add_argument("--cmap", default="magma", help="matplotlib colormap of the colour png (default magma)")
    p.add_argument("--ply", action="store_true", help="also write a coloured point cloud per frame")
    p.add_argument("--side-by-side", action="store_true",
                   help="video input: the depth video shows the input frame on the left of the depth")
    p.add_argument("--npy", action="store_true",
                   help="video input: also write all depth maps as one float32 (frames, H, W) CLIP_depth.npy")
    p.add_argument("--frames", action="store_true",
                   help="video input: also write the per-frame files (npy, 16-bit png, colour png), as for images")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--intrinsics", help="3x3 K (9 numbers) at the input resolution (before --crop), for --ply")
    cam.add_argument("--fov", type=float, help="horizontal field of view of the input in degrees (before --crop), for --ply")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _check_size(height: int, width: int) -> None:
    for flag, v in (("--height", height), ("--width", width)):
        if msg := input_size.problem(flag, v):
            raise UserError(msg)


def _check_output_dir(output: pathlib.Path) -> None:
    if output.exists() and not output.is_dir():
        raise UserError(f"--output {output}: exists and is not a folder")
    parent = output.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"--output {output}: cannot create it, {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"--output {output}: {parent} is not writable")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from borejax.data import DataError, io

        if args.batch_size < 1:
            raise UserError(f"--batch-size {args.batch_size}: must be at least 1")
        if args.png_scale <= 0:
            raise UserError(f"--png-scale {args.png_scale}: must be positive")
        K = None
        if args.ply and args.intrinsics is None and args.fov is None:
            raise UserError("--ply needs the camera: give --intrinsics cam.txt or --fov DEGREES")
        if args.intrinsics is not None:
            try:
                K = io.read_intrinsics(args.intrinsics)
            except DataError as exc:
                raise UserError(f"--intrinsics: {exc}") from None
        if args.fov is not None:
            intrinsics_from_fov(args.fov, 2, 2)  # validates the value before any work
        from borejax import viz

        try:
            viz.colorize(np.ones((1, 1), np.float32), cmap=args.cmap)  # an unknown --cmap fails now
        except ValueError as exc:
            raise UserError(f"--cmap: {exc}") from None
        inp = pathlib.Path(args.input)
        if not inp.exists():
            raise UserError(f"--input {inp}: no such file or folder")
        output = pathlib.Path(args.output) if args.output else inp.with_name(inp.stem + "_depth")
        _check_output_dir(output)
        model, variables, meta = load_depthnet(args.checkpoint)
        height = args.height or int(meta.get("height", DEFAULT_HEIGHT))
        width = args.width or int(meta.get("width", DEFAULT_WIDTH))
        _check_size(height, width)
        predict = make_predictor(model, variables)
        names = run_inference(predict, inp, output, height=height, width=width, batch_size=args.batch_size,
                              ply=args.ply, K=K, fov=args.fov, png_scale=args.png_scale, cmap=args.cmap,
                              crop=args.crop, progress=not args.no_progress, frames=True if args.frames else None,
                              side_by_side=args.side_by_side, npy=args.npy)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote depth for {len(names)} frame(s) to {output}")
    return 0


if __name__ == "__main__":
    # The command line only: a program calling main() keeps its own process and JAX settings.
    from borejax import runtime

    runtime.program_defaults(cache=True)
    sys.exit(main())
