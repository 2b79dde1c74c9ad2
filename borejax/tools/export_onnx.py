"""Export a borejax DepthNet checkpoint to ONNX (opset 17) for ONNX Runtime and TensorRT.

Examples::

    python tools/export_onnx.py --checkpoint runs/nyu --height 256 --width 320 \\
        --output depthnet_256x320.onnx --dynamic-batch --fp16
    python tools/export_onnx.py --checkpoint runs/nyu --height 256 --width 320 \\
        --output depthnet_256x320.onnx --int8 tensorrt --calibration data/nyu

Reads a borejax checkpoint (``borejax.checkpoint`` folder, training workdir, or
``tools/convert_checkpoint.py`` output). Writes ``--output`` (one self-contained .onnx file,
weights inside), with ``--fp16`` also ``<output stem>_fp16.onnx``, with ``--int8 PRESET`` also
``<output stem>_int8_<PRESET>.onnx`` (QDQ, calibrated on frames of ``--calibration``), each copy
with a JSON of its depth against float32 on held-out frames beside it; an int8 copy off float32 by
more than ``--int8-max-abs-rel`` (AbsRel, default 0.01) is refused and nothing is written
(docs/export.md: what stays float and why). Graph: input ``image``
float32 (N, 3, H, W) RGB in [0, 1] (ImageNet normalisation is inside), output ``depth`` float32
(N, 1, H, W). Before anything is written the graph passes ``onnx.checker``, uses only ops that
TensorRT 8.6 / 10 parse (``borejax/export/tensorrt_ops.txt``) and matches the JAX model in ONNX
Runtime to ``--rtol`` (max element-wise relative error on depth, default 1e-4); the file is
written under a temporary name and renamed. ``--report FILE`` stores the checks as JSON.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Sequence

from borejax import input_size


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tools/export_onnx.py",
        description="Export a DepthNet checkpoint to a checked ONNX file (opset 17): input 'image' "
                    "(N,3,H,W) RGB [0,1], output 'depth' (N,1,H,W). Reads --checkpoint; writes "
                    "--output, and <stem>_fp16.onnx with --fp16, <stem>_int8_<preset>.onnx with --int8, "
                    "each copy with its accuracy against float32 in a .json beside it.",
        epilog="examples: python tools/export_onnx.py --checkpoint runs/nyu --height 256 --width 320 "
               "--output depthnet.onnx --dynamic-batch; add --int8 cpu --calibration DIR for an int8 copy "
               "(DIR: images, a video or an SC-Depth dataset root).",
    )
    p.add_argument("--checkpoint", required=True, help="borejax checkpoint folder or training workdir")
    p.add_argument("--height", type=int, required=True, help="input height, a multiple of 32")
    p.add_argument("--width", type=int, required=True, help="input width, a multiple of 32")
    p.add_argument("--output", required=True, help="the .onnx file to write")
    p.add_argument("--dynamic-batch", action="store_true", help="symbolic batch dimension N (default: static)")
    p.add_argument("--batch-size", type=int, default=1, help="static batch size (default 1)")
    p.add_argument("--fp16", action="store_true",
                   help="also write a float16 copy (onnxruntime's converter: float32 I/O, weights clamped to the "
                        "float16 range) and report its error against float32")
    q = p.add_argument_group(
        "int8", "a calibrated QDQ int8 copy, <stem>_int8_<preset>.onnx, with its accuracy in <stem>_int8_<preset>.json; "
                "written only if its depth is within --int8-max-abs-rel of float32 on held-out frames")
    q.add_argument("--int8", choices=("cpu", "tensorrt"),
                   help="cpu: uint8/int8 for onnxruntime's x86 and ARM int8 kernels; tensorrt: symmetric int8, "
                        "Q/DQ on Conv and MatMul inputs (TensorRT explicit quantization, trtexec --int8)")
    q.add_argument("--calibration", metavar="PATH",
                   help="frames to calibrate and check on: a folder of images, a video, or an SC-Depth dataset root "
                        "(calibration from training/train.txt scenes, checks on training/val.txt scenes with GT depth)")
    q.add_argument("--calibration-frames", type=int, default=32, metavar="N",
                   help="frames used for calibration (default 32)")
    q.add_argument("--check-frames", type=int, default=16, metavar="M",
                   help="other frames the int8 and fp16 copies are checked on (default 16)")
    q.add_argument("--calibration-method", choices=("minmax", "entropy", "percentile"), default="minmax",
                   help="how activation ranges are chosen (default minmax)")
    q.add_argument("--int8-max-abs-rel", type=float, default=0.01, metavar="X",
                   help="refuse to write the int8 copy if its depth's AbsRel against float32 exceeds X (default 0.01)")
    q.add_argument("--crop", action="store_true",
                   help="cut calibration frames to the network's aspect ratio first, as borejax.infer --crop")
    q.add_argument("--gt-depth-scale", type=float, default=5000.0, metavar="S",
                   help="a dataset root's GT depth png counts per metre (default 5000, NYU; KITTI 256)")
    p.add_argument("--rtol", type=float, default=1e-4, help="max relative depth error ORT vs JAX (default 1e-4)")
    p.add_argument("--report", help="write the export checks (ops, parity, fp16 error) as JSON here")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from borejax.export.onnx import ExportError, export_depthnet
    from borejax.predict import UserError, load_depthnet

    try:
        for flag, v in (("--height", args.height), ("--width", args.width)):
            if msg := input_size.problem(flag, v):
                raise UserError(msg)
        out = pathlib.Path(args.output)
        if out.suffix != ".onnx":
            raise UserError(f"--output {out}: expected a file name ending in .onnx")
        if not out.parent.is_dir():
            raise UserError(f"--output {out}: folder {out.parent} does not exist")
        if args.int8 and not args.calibration:
            raise UserError("--int8 needs --calibration PATH (a folder of images, a video or an SC-Depth dataset root)")
        if args.calibration and not pathlib.Path(args.calibration).exists():
            raise UserError(f"--calibration {args.calibration}: no such file or folder")
        if args.report and not pathlib.Path(args.report).parent.is_dir():
            raise UserError(f"--report {args.report}: folder does not exist")
        model, variables, meta = load_depthnet(args.checkpoint)
        report = export_depthnet(
            variables, encoder=meta.get("encoder", "mpvit_tiny"), height=args.height, width=args.width,
            output=out, dynamic_batch=args.dynamic_batch, batch_size=args.batch_size, fp16=args.fp16,
            int8=args.int8, calibration=args.calibration, calibration_frames=args.calibration_frames,
            check_frames=args.check_frames, calibration_method=args.calibration_method,
            int8_max_abs_rel=args.int8_max_abs_rel, crop=args.crop, gt_depth_scale=args.gt_depth_scale,
            rtol=args.rtol)
    except (UserError, ValueError, ExportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.report:
        from borejax.data.io import write_json

        write_json(args.report, report, sort_keys=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
