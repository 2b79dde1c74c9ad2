"""Turn a video file or a folder of images into one SC-Depth training scene.

Reads a video (anything cv2.VideoCapture opens) or a folder of jpg/png frames (sorted by name) and
the camera intrinsics (a 3x3 K file at the input resolution, or a horizontal field of view). Writes
`OUTPUT/training/<scene>/000000.jpg ...` and `cam.txt` (K at the written resolution), and adds the
scene to `OUTPUT/training/train.txt` (or val.txt, see --list). Frames that barely differ from the
last kept frame (a static camera gives no parallax) are dropped: the mean absolute difference of
small grey versions, computed in float32 (uint8 subtraction would wrap around), must reach
--min-diff grey levels. The scene is written to a temporary folder and renamed when complete.

--height/--width resize every frame, K with it. When the output's aspect ratio differs from the
input's (16:9 video to 256x320), the resize stretches the picture (K's fx and fy then differ, and
the losses use both); --crop first cuts the largest centred window of the output's aspect ratio,
so pixels stay square and the camera at inference can be prepared the same way.

Example::

    python tools/video_to_dataset.py --input walk.mp4 --output data/mine --scene walk \\
        --hfov 70 --height 256 --width 320 --crop
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
from typing import Iterator

import cv2
import numpy as np


from borejax.data import DataError
from borejax.data import io as dio
from borejax.data import transforms


def read_frames(source: pathlib.Path) -> tuple[Iterator[np.ndarray], int | None]:
    """RGB uint8 frames of a video file or image folder, and their count when known."""
    if source.is_dir():
        files = dio.list_images(source)
        if not files:
            raise DataError(f"{source}: no images found (expected *.jpg or *.png)")
        return (dio.read_image(f) for f in files), len(files)
    if not source.is_file():
        raise DataError(f"{source}: input not found (expected a video file or a folder of images)")
    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
        raise DataError(f"{source}: cannot open as a video (expected a format OpenCV can decode)")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None

    def frames():
        try:
            while True:
                ok, bgr = cap.read()
                if not ok:
                    return
                yield np.ascontiguousarray(bgr[:, :, ::-1])
        finally:
            cap.release()

    return frames(), count


def intrinsics_from_hfov(hfov_deg: float, height: int, width: int) -> np.ndarray:
    """Pinhole K with square pixels and the principal point at the image centre."""
    if not 1.0 < hfov_deg < 179.0:
        raise DataError(f"--hfov must be between 1 and 179 degrees, got {hfov_deg}")
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def grey_signature(rgb: np.ndarray, size: int) -> np.ndarray:
    """Small float32 grey version of a frame for the motion test."""
    h, w = rgb.shape[:2]
    scale = size / max(h, w)
    small = cv2.resize(rgb, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32)


def convert(source, output, scene: str, *, K: np.ndarray | None = None, hfov: float | None = None,
            height: int | None = None, width: int | None = None, crop: bool = False, min_diff: float = 2.0,
            diff_size: int = 64, max_frames: int | None = None, ext: str = ".jpg", scene_list: str | None = "train",
            overwrite: bool = False, progress: bool = True) -> pathlib.Path:
    """Write the scene; returns its folder. See the module docstring."""
    from tqdm import tqdm

    source, output = pathlib.Path(source), pathlib.Path(output)
    if (K is None) == (hfov is None):
        raise DataError("give exactly one of --K (a 3x3 K file) or --hfov (degrees)")
    if (height is None) != (width is None):
        raise DataError("--height and --width go together (or leave both out to keep the input size)")
    if crop and height is None:
        raise DataError("--crop needs --height and --width (the aspect ratio to crop to)")
    if not scene or "/" in scene or scene.startswith("."):
        raise DataError(f"--scene must be a plain folder name, got {scene!r}")
    frames, count = read_frames(source)
    final = output / "training" / scene
    kept, last_sig, in_size = 0, None, None
    with dio.atomic_directory(final, overwrite=overwrite) as tmp:
        bar = tqdm(frames, total=count, desc=f"{source.name} -> {final}", unit="frame", disable=not progress)
        for rgb in bar:
            if in_size is None:
                in_size = rgb.shape[:2]
                y0, x0, ch, cw = transforms.centre_crop_box(*in_size, height, width) if crop else (0, 0, *in_size)
            elif rgb.shape[:2] != in_size:
                raise DataError(f"{source}: frame size changed from {in_size} to {rgb.shape[:2]} (expected one size)")
            sig = grey_signature(rgb, diff_size)
            if last_sig is not None and float(np.mean(np.abs(sig - last_sig))) < min_diff:
                continue
            last_sig = sig
            out = transforms.resize(rgb[y0:y0 + ch, x0:x0 + cw], height, width) if height else rgb
            dio.write_image(tmp / f"{kept:06d}{ext}", out)
            kept += 1
            bar.set_postfix(kept=kept)
            if max_frames is not None and kept >= max_frames:
                break
        bar.close()
        if in_size is None:
            raise DataError(f"{source}: no frames could be read")
        if kept < 3:
            raise DataError(f"{source}: only {kept} frame(s) kept, a training sample needs 3 "
                            f"(lower --min-diff, now {min_diff})")
        h0, w0 = in_size
        if K is None:
            K = intrinsics_from_hfov(hfov, h0, w0)
        if height:
            K = transforms.scale_intrinsics(transforms.crop_intrinsics(K, x0, y0), width / cw, height / ch)
        dio.write_text(tmp / "cam.txt", dio.format_matrix(K))
    if scene_list:
        list_path = output / "training" / f"{scene_list}.txt"
        names = dio.read_list(list_path) if list_path.is_file() else []
        if scene not in names:
            dio.write_text(list_path, "".join(n + "\n" for n in names + [scene]))
    return final


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description="Video file or image folder + intrinsics -> one SC-Depth training scene. Reads --input and --K; "
        "writes OUTPUT/training/<scene>/{000000.jpg,...,cam.txt} and appends the scene to OUTPUT/training/train.txt "
        "(see --list). Near-static frames are dropped.",
        epilog="example: python tools/video_to_dataset.py --input walk.mp4 --output data/mine --scene walk --hfov 70 "
        "--height 256 --width 320 --crop",
    )
    parser.add_argument("--input", required=True, type=pathlib.Path, help="video file or folder of jpg/png frames")
    parser.add_argument("--output", required=True, type=pathlib.Path, help="dataset root (created if missing)")
    parser.add_argument("--scene", default=None, help="scene folder name (default: input file/folder name)")
    cam = parser.add_mutually_exclusive_group(required=True)
    cam.add_argument("--K", type=pathlib.Path, help="text file with the 3x3 camera matrix at the input resolution")
    cam.add_argument("--hfov", type=float, help="horizontal field of view in degrees (square pixels, centred)")
    parser.add_argument("--height", type=int, default=None, help="resize frames to this height (with --width)")
    parser.add_argument("--width", type=int, default=None, help="resize frames to this width (with --height)")
    parser.add_argument("--crop", action="store_true",
                        help="centre-crop to the --height/--width aspect ratio before resizing (square pixels)")
    parser.add_argument("--min-diff", type=float, default=2.0,
                        help="keep a frame when its mean abs grey difference to the last kept one is at least this "
                        "(0-255 scale; default 2.0)")
    parser.add_argument("--diff-size", type=int, default=64, help="longer side of the grey comparison image (default 64)")
    parser.add_argument("--max-frames", type=int, default=None, help="stop after this many kept frames")
    parser.add_argument("--ext", choices=[".jpg", ".png"], default=".jpg", help="frame file type (default .jpg)")
    parser.add_argument("--list", choices=["train", "val", "none"], default="train", help="scene list to add it to")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing scene folder")
    args = parser.parse_args(argv)
    try:
        K = dio.read_intrinsics(args.K) if args.K is not None else None
        folder = convert(args.input, args.output, args.scene or args.input.stem, K=K, hfov=args.hfov,
                         height=args.height, width=args.width, crop=args.crop, min_diff=args.min_diff,
                         diff_size=args.diff_size,
                         max_frames=args.max_frames, ext=args.ext, scene_list=None if args.list == "none" else args.list,
                         overwrite=args.overwrite)
    except DataError as e:
        parser.error(str(e))
    n = len(dio.list_images(folder))
    print(f"{folder}: {n} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
