#!/usr/bin/env python
"""Convert an official PyTorch checkpoint into a borejax checkpoint directory.

Reads FILE (.ckpt / .pth / .pt via torch with weights_only=True, or .npz of a state dict) and
writes an orbax checkpoint plus borejax.json (see borejax/checkpoint.py) that
`borejax.checkpoint.load_variables` reads.

  python tools/convert_checkpoint.py --input bore_depth_nyu.ckpt --output weights/nyu
      # a Lightning .ckpt holding both nets writes weights/nyu/depthnet and weights/nyu/posenet
  python tools/convert_checkpoint.py --input depthnet.npz --output weights/depthnet --model depthnet
  python tools/convert_checkpoint.py --input mpvit_tiny.pth --output weights/mpvit_tiny --model mpvit_tiny
  python tools/convert_checkpoint.py --input upernet_mpvit_tiny.pth --output weights/teacher --model segnet_encoder
  python tools/convert_checkpoint.py --input resnet18-f37072fd.pth --output weights/pose_init --model posenet_encoder

--model auto (the default): a state dict with `depth_net.` / `pose_net.` keys writes one directory
per net found, OUTPUT/depthnet and OUTPUT/posenet; a bare DepthNet or PoseNet state dict (keys
`encoder.stem.*` + `decoder.*`, or `encoder.encoder.conv1.*`) writes OUTPUT itself. Anything else
needs an explicit --model. An explicit --model converts that one net into OUTPUT.
"""

from __future__ import annotations

import argparse
import pathlib
import sys


from borejax import checkpoint, convert
from borejax.models.mpvit import ENCODER_CONFIGS


def _guess_single(state_dict) -> str | None:
    keys = set(state_dict)
    if any(k.startswith("encoder.encoder.conv1.") for k in keys) and any(k.startswith("decoder.conv_squeeze.") for k in keys):
        return "posenet"
    if any(k.startswith("encoder.stem.") for k in keys) and any(k.startswith("decoder.") for k in keys):
        return "depthnet"
    return None


def plan(state_dict, model: str, output: pathlib.Path) -> list[tuple[str, pathlib.Path]]:
    """(model name, output directory) pairs to write."""
    if model != "auto":
        return [(model, output)]
    nets = convert.nets_in(state_dict)
    if nets:
        return [(net, output / net) for net in nets]
    guess = _guess_single(state_dict)
    if guess is None:
        raise SystemExit(
            "convert_checkpoint: cannot tell which network this state dict holds (no depth_net. / pose_net. "
            f"prefix, not a bare DepthNet or PoseNet); pass --model, one of {', '.join(convert.MODEL_NAMES)}"
        )
    return [(guess, output)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--input", required=True, type=pathlib.Path, help="PyTorch .ckpt/.pth/.pt or .npz state dict")
    parser.add_argument("--output", required=True, type=pathlib.Path, help="borejax checkpoint directory to write")
    parser.add_argument("--model", default="auto", choices=("auto", *convert.MODEL_NAMES),
                        help="what the state dict holds (default: auto, see below)")
    parser.add_argument("--encoder", default="mpvit_tiny", choices=sorted(ENCODER_CONFIGS),
                        help="DepthNet's encoder size (default: mpvit_tiny)")
    args = parser.parse_args(argv)

    try:
        state_dict = convert.load_state_dict(args.input)
    except (FileNotFoundError, ValueError, ImportError) as e:
        raise SystemExit(f"convert_checkpoint: {e}") from None
    for model, out_dir in plan(state_dict, args.model, args.output):
        try:
            variables = convert.from_torch(state_dict, model, encoder=args.encoder)
        except convert.ConversionError as e:
            raise SystemExit(f"convert_checkpoint: {args.input}: {e}") from None
        metadata = {"model": model, "source": args.input.name, "converted_by": "tools/convert_checkpoint.py"}
        if model == "depthnet":
            metadata["encoder"] = args.encoder
        elif model in ENCODER_CONFIGS or model == "segnet_encoder":
            metadata["encoder"] = "mpvit_tiny_mlp4" if model == "segnet_encoder" else model
        path = checkpoint.save_variables(out_dir, variables, metadata)
        print(f"wrote {model} ({args.input.name}) to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
