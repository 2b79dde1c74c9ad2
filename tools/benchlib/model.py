"""Section `model`: jitted DepthNet forward on the CPU — latency, compile time, FLOPs, fraction of
the matmul peak measured in the same run."""

from __future__ import annotations

import argparse
from typing import Any

import jax
import jax.numpy as jnp

from benchlib import common

DESCRIPTION = "DepthNet forward latency (jit, batch 1), compile time, XLA FLOPs and fraction of matmul peak"
COLUMNS = [
    ("size", "input HxW"),
    ("batch", "batch"),
    ("median_ms", "median ms"),
    ("min_ms", "min ms"),
    ("iters", "runs"),
    ("trace_s", "trace+lower s"),
    ("compile_s", "compile s"),
    ("gflop", "GFLOP (XLA)"),
    ("gflops", "GFLOP/s"),
    ("peak_fraction", "of matmul peak"),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="256x320,256x832", help="comma-separated HxW (default: 256x320,256x832)")
    parser.add_argument("--batch", type=int, default=1, help="batch size (default: 1)")
    parser.add_argument("--encoder", default="mpvit_tiny", help="DepthNet encoder (default: mpvit_tiny)")
    parser.add_argument("--iters", type=int, default=20, help="timed runs after warm-up (default: 20; --quick: 3)")


def _parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"bench model: --sizes entry {text!r} is not HxW, e.g. 256x320") from None
    return h, w


def run(args: argparse.Namespace) -> dict[str, Any]:
    from borejax import ops
    from borejax.models import DepthNet, init_variables

    iters = 3 if args.quick else args.iters
    warmup = 1 if args.quick else 3
    sizes = [_parse_size(s) for s in args.sizes.split(",") if s]
    peak = common.matmul_peak_gflops(1024 if args.quick else 2048, iters=3 if args.quick else 10)
    model = DepthNet(encoder=args.encoder, ops=ops.for_backend())
    variables = init_variables(model, 0, jnp.zeros((1, 64, 64, 3)))
    forward = jax.jit(model.apply)
    rows = []
    for h, w in sizes:
        x = jax.random.normal(jax.random.PRNGKey(0), (args.batch, h, w, 3), jnp.float32)
        compiled, trace_s, compile_s = common.compile_timed(forward, variables, x)
        stats = common.time_call(lambda: compiled(variables, x), warmup=warmup, iters=iters)
        flops = common.flops_of(compiled)
        gflops = None if flops is None else flops / (stats["median_ms"] * 1e-3) / 1e9
        rows.append({
            "size": f"{h}x{w}", "batch": args.batch, **stats, "trace_s": trace_s, "compile_s": compile_s,
            "gflop": None if flops is None else flops / 1e9, "gflops": gflops,
            "peak_fraction": None if gflops is None else gflops / peak,
        })
    notes = [f"matmul peak (jitted f32 matmul, same run): {peak:.1f} GFLOP/s",
             f"encoder {args.encoder}; latency = median wall time of {iters} blocked calls after {warmup} warm-up calls"]
    return {"rows": rows, "columns": COLUMNS, "matmul_peak_gflops": peak, "notes": notes}
