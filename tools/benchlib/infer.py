"""Section `infer`: DepthNet inference latency on the CPU, batch 1 — borejax's ONNX file and the
official PyTorch DepthNet's ONNX export in ONNX Runtime, and the jitted JAX model, interleaved in
one process (a round runs each engine once, the order alternating between rounds), at 256x320 and 256x832.

  python tools/bench.py infer --json benchmarks/infer.json
  python tools/bench.py infer --baseline old=/tmp/old_320.onnx --baseline old=/tmp/old_832.onnx

borejax's graph is written by `borejax.export.onnx.export_depthnet` (what `tools/export_onnx.py`
writes, its checks included) from `--checkpoint` (default the default run's, runs/default); the
PyTorch graph by tools/benchlib/torch_onnx.py. `--baseline NAME=FILE` adds other ONNX files (an
older export, say), each timed at the size its static input shape has. ONNX Runtime: CPU, 2
intra-op threads, spinning off (spinning threads of one session slow the others in the process).
Needs the `export` and `torch` extras.
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import tempfile

DESCRIPTION = "DepthNet batch-1 latency: borejax ONNX, PyTorch's ONNX export (both ORT) and jitted JAX, interleaved"
COLUMNS = [
    ("size", "size"),
    ("batch", "batch"),
    ("engine", "engine"),
    ("median_ms", "median ms"),
    ("min_ms", "min ms"),
    ("max_ms", "max ms"),
    ("vs", "vs borejax ONNX"),
    ("nodes", "ONNX nodes"),
]
THREADS = 2
OURS = "borejax ONNX (ORT)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=None, metavar="DIR",
                        help="trained DepthNet checkpoint or workdir (default runs/default; --quick: random weights)")
    parser.add_argument("--sizes", default="256x320,256x832", help="comma-separated HxW (default 256x320,256x832)")
    parser.add_argument("--rounds", type=int, default=20, help="timed rounds after 3 warm-up rounds (default 20)")
    parser.add_argument("--baseline", action="append", default=[], metavar="NAME=FILE",
                        help="another ONNX file to time beside them, at its own input size (repeatable)")
    parser.add_argument("--no-torch", action="store_true", help="leave out the PyTorch export (no torch extra)")


def _baselines(specs: list[str]) -> dict[tuple[int, int], dict[str, pathlib.Path]]:
    import onnx

    out: dict[tuple[int, int], dict[str, pathlib.Path]] = {}
    for spec in specs:
        name, sep, file = spec.partition("=")
        path = pathlib.Path(file)
        if not sep or not name or not path.is_file():
            raise SystemExit(f"bench infer: --baseline {spec!r}: expected NAME=FILE with an existing ONNX file")
        dims = [d.dim_value for d in onnx.load(str(path), load_external_data=False).graph.input[0].type.tensor_type.shape.dim]
        if len(dims) != 4 or not all(dims):
            raise SystemExit(f"bench infer: --baseline {spec!r}: input shape {dims} is not a static (N, 3, H, W)")
        out.setdefault((dims[2], dims[3]), {})[name] = path
    return out


def run(args: argparse.Namespace) -> dict:
    import jax
    import numpy as np
    import onnx

    from benchlib.onnx import _variables
    from benchlib.onnx_compare import interleaved
    from borejax import ops
    from borejax.export import onnx as bx_onnx
    from borejax.infer import depth_forward
    from borejax.models import DepthNet

    sizes = [(64, 96)] if args.quick else [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")]
    rounds, warmup = (2, 1) if args.quick else (args.rounds, 3)
    baselines = _baselines(args.baseline)
    encoder, variables, weights = _variables(args, args.quick)
    model = DepthNet(encoder=encoder, ops=ops.for_backend())
    fwd = depth_forward()
    rows, notes = [], [f"weights: {weights}; {rounds} interleaved rounds after {warmup} warm-up rounds"]
    with tempfile.TemporaryDirectory(prefix="borejax-bench-infer-") as tmp:
        for height, width in sizes:
            ours = pathlib.Path(tmp) / f"borejax_{height}x{width}.onnx"
            bx_onnx.export_depthnet(variables, encoder=encoder, height=height, width=width, output=ours, log=None,
                                    progress=False)
            files = {OURS: ours}
            if not args.no_torch:
                from benchlib import torch_onnx

                files["PyTorch ONNX export (ORT)"] = torch_onnx.export_depthnet(
                    pathlib.Path(tmp) / f"torch_{height}x{width}.onnx", height, width)
            files.update({f"{name} (ORT)": path for name, path in baselines.get((height, width), {}).items()})
            image = np.random.default_rng(0).uniform(0, 1, (1, height, width, 3)).astype(np.float32)
            nchw = np.ascontiguousarray(image.transpose(0, 3, 1, 2))
            sessions = {k: bx_onnx.ort_session(str(p), threads=THREADS, spinning=False) for k, p in files.items()}
            fns = {k: (lambda s=s: s.run(None, {s.get_inputs()[0].name: nchw})) for k, s in sessions.items()}
            jax.block_until_ready(fwd(model, variables, image))  # compile outside the timed rounds
            fns["JAX jit (CPU ops)"] = lambda: jax.block_until_ready(fwd(model, variables, image))
            times = {k: [1e3 * x for x in t] for k, t in interleaved(fns, rounds, warmup).items()}
            ref = statistics.median(times[OURS])
            for k, t in times.items():
                med = statistics.median(t)
                nodes = len(onnx.load(str(files[k]), load_external_data=False).graph.node) if k in files else None
                rows.append({"size": f"{height}x{width}", "batch": 1, "engine": k, "median_ms": round(med, 1),
                             "min_ms": round(min(t), 1), "max_ms": round(max(t), 1),
                             "vs": None if k == OURS else f"{med / ref:.2f}x the time", "nodes": nodes})
    notes.append("ONNX Runtime sessions: CPU, 2 intra-op threads, spinning off, default (all) graph optimisations")
    return {"rows": rows, "columns": COLUMNS, "notes": notes}
