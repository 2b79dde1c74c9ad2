"""Pseudo-depth labels from a teacher depth model exported to ONNX (e.g. Depth Anything V2 Small).

Reads every frame of the dataset's training scenes (`ROOT/training/<scene>/*.jpg|png`, the scenes
of train.txt and val.txt unless --scenes is given) and the ONNX model; runs the model through
onnxruntime; writes `ROOT/training/<scene>/<pseudo-dir>/<frame stem>.png` (uint16) plus
`<pseudo-dir>/scale.txt` ("<file> <units per count>" per frame) for every scene. Each scene's folder is
written under a temporary name and renamed when complete.

Teacher conventions are flags: the input size (`--input-size HxW`, default: the model's static
input shape), the normalisation (`--mean`, `--std`, applied to RGB in [0,1]), the layout (NCHW or
NHWC) and the output kind: `depth` (larger = farther) is stored as is; `disparity` (affine-invariant
inverse depth, what Depth Anything and MiDaS give) is turned into depth as 1 / max(d, min_disp·max d),
which assumes its shift is near zero. Either way the result is depth up to an unknown scale, which is
all borejax's boundary loss uses; each frame is stored normalised to the 16-bit range (0 = invalid).

Example::

    python tools/make_pseudo_depth.py --model depth_anything_v2_vits.onnx --root data/nyu \\
        --output-kind disparity --input-size 518x518
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np


from borejax.data import DataError
from borejax.data import folders, transforms
from borejax.data import io as dio

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Teacher:
    """An ONNX depth model with its input/output conventions."""

    def __init__(self, model: str | pathlib.Path, *, input_size: tuple[int, int] | None = None,
                 mean=IMAGENET_MEAN, std=IMAGENET_STD, layout: str = "nchw", output_kind: str = "disparity",
                 min_disp: float = 0.01, threads: int | None = None):
        import onnxruntime as ort

        model = pathlib.Path(model)
        if not model.is_file():
            raise DataError(f"{model}: ONNX model not found")
        if output_kind not in ("depth", "disparity"):
            raise DataError(f"--output-kind must be 'depth' or 'disparity', got {output_kind!r}")
        if layout not in ("nchw", "nhwc"):
            raise DataError(f"--layout must be 'nchw' or 'nhwc', got {layout!r}")
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for bad files
            raise DataError(f"{model}: onnxruntime cannot load it ({e})") from None
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        shape = list(inp.shape)
        if len(shape) != 4:
            raise DataError(f"{model}: expected a 4-D image input, got shape {shape}")
        hw = shape[2:4] if layout == "nchw" else shape[1:3]
        if input_size is None:
            if not all(isinstance(v, int) for v in hw):
                raise DataError(f"{model}: input size is dynamic ({hw}); pass --input-size HxW")
            input_size = (int(hw[0]), int(hw[1]))
        self.input_size = input_size
        self.mean = np.asarray(mean, np.float32)
        self.std = np.asarray(std, np.float32)
        self.layout, self.output_kind, self.min_disp = layout, output_kind, float(min_disp)

    def depth(self, rgb: np.ndarray) -> np.ndarray:
        """Relative depth (float32, the image's own size; 0 where the output is unusable)."""
        h, w = rgb.shape[:2]
        x = transforms.resize(rgb, *self.input_size).astype(np.float32) / np.float32(255.0)
        x = (x - self.mean) / self.std
        x = x.transpose(2, 0, 1)[None] if self.layout == "nchw" else x[None]
        out = np.asarray(self.session.run(None, {self.input_name: np.ascontiguousarray(x, np.float32)})[0], np.float32)
        out = np.squeeze(out)
        if out.ndim != 2:
            raise DataError(f"teacher output has shape {out.shape}; expected one map (1,1,H,W), (1,H,W) or (H,W)")
        out = transforms.resize(out, h, w)
        finite = np.isfinite(out)
        if self.output_kind == "depth":
            return np.where(finite & (out > 0), out, 0.0).astype(np.float32)
        peak = float(out[finite].max()) if finite.any() else 0.0
        if peak <= 0:
            return np.zeros_like(out)
        disp = np.maximum(np.where(finite, out, 0.0), self.min_disp * peak)
        return (1.0 / disp).astype(np.float32)


def encode_depth(depth: np.ndarray) -> tuple[np.ndarray, float]:
    """uint16 counts using the full range, and the units per count (0 stays 0 = invalid)."""
    peak = float(depth.max())
    if peak <= 0:
        return np.zeros(depth.shape, np.uint16), 1.0
    scale = peak / 65535.0
    counts = np.where(depth > 0, np.clip(np.round(depth / scale), 1, 65535), 0).astype(np.uint16)
    return counts, scale


def process_scene(teacher: Teacher, scene_dir: pathlib.Path, pseudo_dir: str, overwrite: bool, bar=None) -> int:
    frames = dio.list_images(scene_dir)
    if not frames:
        raise DataError(f"{scene_dir}: no images found (expected *.jpg or *.png frames)")
    with dio.atomic_directory(scene_dir / pseudo_dir, overwrite=overwrite) as tmp:
        lines = []
        for f in frames:
            counts, scale = encode_depth(teacher.depth(dio.read_image(f)))
            dio.write_png(tmp / f"{f.stem}.png", counts)
            lines.append(f"{f.stem}.png {scale:.9g}\n")
            if bar is not None:
                bar.update(1)
        dio.write_text(tmp / "scale.txt", "".join(lines))
    return len(frames)


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 518x518, got {text!r}") from None
    return h, w


def parse_triple(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    return values


def main(argv=None) -> int:
    from tqdm import tqdm

    parser = argparse.ArgumentParser(
        description="Run an ONNX teacher depth model over ROOT/training/<scene>/ frames and write 16-bit pseudo-depth "
        "pngs plus scale.txt into each scene's <pseudo-dir>/ (reads --model and the frames; writes only those folders).",
        epilog="example: python tools/make_pseudo_depth.py --model depth_anything_v2_vits.onnx --root data/nyu "
        "--output-kind disparity --input-size 518x518",
    )
    parser.add_argument("--model", required=True, type=pathlib.Path, help="teacher model, .onnx")
    parser.add_argument("--root", required=True, type=pathlib.Path, help="dataset root (with training/)")
    parser.add_argument("--scenes", nargs="*", default=None, help="scene names (default: those in train.txt and val.txt)")
    parser.add_argument("--pseudo-dir", default=folders.PSEUDO_DIR, help=f"output folder name per scene (default {folders.PSEUDO_DIR})")
    parser.add_argument("--output-kind", choices=["depth", "disparity"], required=True,
                        help="what the model outputs: depth (larger = farther) or disparity (larger = nearer)")
    parser.add_argument("--input-size", type=parse_size, default=None, help="model input HxW (default: the model's static shape)")
    parser.add_argument("--mean", type=parse_triple, default=IMAGENET_MEAN, help="RGB mean on [0,1] input (default ImageNet)")
    parser.add_argument("--std", type=parse_triple, default=IMAGENET_STD, help="RGB std (default ImageNet)")
    parser.add_argument("--layout", choices=["nchw", "nhwc"], default="nchw", help="model input layout (default nchw)")
    parser.add_argument("--min-disp", type=float, default=0.01,
                        help="disparity floor as a fraction of the frame's maximum (caps far depth; default 0.01)")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    parser.add_argument("--overwrite", action="store_true", help="replace existing pseudo-depth folders")
    args = parser.parse_args(argv)
    try:
        teacher = Teacher(args.model, input_size=args.input_size, mean=args.mean, std=args.std, layout=args.layout,
                          output_kind=args.output_kind, min_disp=args.min_disp, threads=args.threads)
        if args.scenes:
            names = list(args.scenes)
        else:
            names = []
            for split in ("train", "val"):
                if (args.root / "training" / f"{split}.txt").is_file():
                    names += [n for n in folders.read_scene_list(args.root, split) if n not in names]
            if not names:
                raise DataError(f"{args.root / 'training'}: no train.txt / val.txt; pass --scenes")
        scene_dirs = [args.root / "training" / n for n in names]
        for d in scene_dirs:
            if not d.is_dir():
                raise DataError(f"{d}: scene folder not found")
            if (d / args.pseudo_dir).exists() and not args.overwrite:
                raise DataError(f"{d / args.pseudo_dir}: already exists (pass --overwrite to replace it)")
        total = sum(len(dio.list_images(d)) for d in scene_dirs)
        with tqdm(total=total, desc="pseudo depth", unit="frame") as bar:
            for d in scene_dirs:
                process_scene(teacher, d, args.pseudo_dir, args.overwrite, bar)
    except DataError as e:
        parser.error(str(e))
    print(f"wrote {args.pseudo_dir}/ for {len(scene_dirs)} scene(s) under {args.root / 'training'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
