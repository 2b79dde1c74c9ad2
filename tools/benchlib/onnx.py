"""ONNX benchmark: DepthNet latency in ONNX Runtime (CPU, 2 intra-op threads) vs the jitted JAX
model, at 256x320 and 256x832, batch 1 and 8, and the fraction of the FLOP roofline reached.

What is timed: one ``session.run`` / one jitted call on an input already in memory (inference only:
no image decoding, resizing or copies to disk), median over the iterations after warm-up. The
graph is exported exactly as ``tools/export_onnx.py`` does (random weights: the speed does not
depend on their values), once per size with a dynamic batch. FLOPs: the network costs ≈ 13.7 GFLOP
at 256x320 and ≈ 35.7 GFLOP at 256x832 per image (other sizes scale with the pixel count); the peak
is ``tools/benchlib/common.py``'s matmul measurement when that module offers one, else a jitted
float32 2048x2048 matmul timed here.

Used by the ``tools/bench.py`` dispatcher: ``run(args)`` returns a list of row dicts; ``args`` may be
a namespace with ``quick`` (small input, few iterations: only checks that the code runs) and
``profile`` (print ONNX Runtime's per-op-type time share), or a bool (quick). Example::

    .venv/bin/python tools/benchlib/onnx.py --quick --profile
"""

from __future__ import annotations

import collections
import json
import pathlib
import statistics
import sys
import tempfile
import time

# Run as a script, this file's folder is sys.path[0] and its name would shadow the onnx package.
_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parents[1]))

SIZES = ((256, 320), (256, 832))
BATCHES = (1, 8)
THREADS = 2
GFLOP_PER_IMAGE = {(256, 320): 13.7, (256, 832): 35.7}


def gflop_per_image(height: int, width: int) -> float:
    if (height, width) in GFLOP_PER_IMAGE:
        return GFLOP_PER_IMAGE[(height, width)]
    return GFLOP_PER_IMAGE[(256, 320)] * height * width / (256 * 320)


def peak_gflops() -> tuple[float, str]:
    """(GFLOP/s, source): the shared matmul peak if tools/benchlib/common.py has it, else our own."""
    try:
        from tools.benchlib import common  # type: ignore
    except ImportError:
        common = None
    for name in ("matmul_peak_gflops", "peak_gflops", "matmul_gflops"):
        fn = getattr(common, name, None) if common is not None else None
        if callable(fn):
            return float(fn()), f"tools/benchlib/common.py:{name}"
    import jax
    import jax.numpy as jnp

    n = 2048
    a = jnp.ones((n, n), jnp.float32)
    mm = jax.jit(lambda x, y: x @ y)
    jax.block_until_ready(mm(a, a))
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(mm(a, a))
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / min(times) / 1e9, "jitted 2048x2048 float32 matmul (this script)"


def _time(fn, iters: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def profile_op_types(session_factory, feed: dict, runs: int = 3) -> list[tuple[str, float]]:
    """(op type, share of kernel time) from ONNX Runtime's profiler, largest first."""
    with tempfile.TemporaryDirectory() as tmp:
        sess = session_factory(profile_prefix=str(pathlib.Path(tmp) / "ort"))
        for _ in range(runs):
            sess.run(None, feed)
        events = json.loads(pathlib.Path(sess.end_profiling()).read_text())
    total = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            total[e["args"]["op_name"]] += e["dur"]
    s = sum(total.values()) or 1
    return [(k, v / s) for k, v in total.most_common()]


def run(args=None) -> list[dict]:
    import jax
    import numpy as np

    from borejax.export import onnx as bx_onnx
    from borejax.export import graph as graph_opt
    from borejax.infer import depth_forward
    from borejax.models import DepthNet

    quick = bool(args) if isinstance(args, bool) else bool(getattr(args, "quick", False))
    profile = bool(getattr(args, "profile", False))
    sizes = ((64, 96),) if quick else SIZES
    batches = (1, 2) if quick else BATCHES
    iters, warmup = (2, 1) if quick else (10, 2)
    peak, peak_src = peak_gflops()

    model = DepthNet()
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), jax.numpy.zeros((1, 64, 64, 3)))
    rng = np.random.default_rng(0)
    variables = jax.tree.map(lambda s: (0.05 * rng.standard_normal(s.shape)).astype(np.float32), shapes)
    variables["batch_stats"] = jax.tree.map(lambda a: np.abs(a) + 1.0, variables["batch_stats"])
    rows = []
    for height, width in sizes:
        fn = bx_onnx.depth_graph_fn(model, variables)
        t0 = time.perf_counter()
        graph = graph_opt.optimize(bx_onnx.trace_onnx(fn, (1, 3, height, width), dynamic_batch=True, optimize=False))
        bx_onnx.set_io_shapes(graph, "N", height, width)
        export_s = time.perf_counter() - t0
        sess = bx_onnx.ort_session(graph, threads=THREADS)
        for batch in batches:
            image = rng.uniform(0, 1, (batch, 3, height, width)).astype(np.float32)
            feed = {bx_onnx.INPUT_NAME: image}
            ort_t = _time(lambda: sess.run(None, feed), iters, warmup)
            nhwc = np.ascontiguousarray(image.transpose(0, 2, 3, 1))
            fwd = depth_forward()
            t0 = time.perf_counter()
            jax.block_until_ready(fwd(model, variables, nhwc))
            compile_s = time.perf_counter() - t0
            jax_t = _time(lambda: jax.block_until_ready(fwd(model, variables, nhwc)), iters, warmup)
            gflop = gflop_per_image(height, width) * batch
            for engine, times, extra in (("onnxruntime", ort_t, {"export_s": round(export_s, 1)}),
                                         ("jax_jit", jax_t, {"compile_s": round(compile_s, 1)})):
                med = statistics.median(times)
                rows.append({
                    "benchmark": f"onnx.depthnet.{engine}",
                    "config": f"{height}x{width} batch {batch}, "
                              + (f"intra_op_num_threads={THREADS}" if engine == "onnxruntime" else
                                 f"XLA {jax.devices()[0].platform}"),
                    "value": round(1000 * med, 2),
                    "unit": "ms/batch (median)",
                    "min_ms": round(1000 * min(times), 2),
                    "gflop": round(gflop, 2),
                    "roofline_fraction": round(gflop / med / peak, 3),
                    "peak_gflops": round(peak, 1),
                    "peak_source": peak_src,
                    "iters": iters,
                    **extra,
                })
        if profile:
            share = profile_op_types(lambda **kw: bx_onnx.ort_session(graph, threads=THREADS, **kw),
                                     {bx_onnx.INPUT_NAME: rng.uniform(0, 1, (1, 3, height, width)).astype(np.float32)})
            print(f"ONNX Runtime op-type share at {height}x{width} batch 1:", file=sys.stderr)
            for op, frac in share[:12]:
                print(f"  {op:24s} {100 * frac:5.1f}%", file=sys.stderr)
    return rows


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(
        description="Time DepthNet in ONNX Runtime (2 threads) and jitted JAX at 256x320 and 256x832, "
        "batch 1 and 8, with the FLOP-roofline fraction; prints one row per case. Reads and writes no "
        "files (the ONNX graph stays in memory)."
    )
    p.add_argument("--quick", action="store_true", help="64x96, batch 1 and 2, 2 iterations: only checks that it runs")
    p.add_argument("--profile", action="store_true", help="also print ONNX Runtime's per-op-type time share")
    for row in run(p.parse_args()):
        print(row)
