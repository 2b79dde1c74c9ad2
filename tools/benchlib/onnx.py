"""ONNX benchmark: DepthNet in ONNX Runtime (CPU, 2 intra-op threads) at float32, int8 (both
presets of ``tools/export_onnx.py --int8``) and float16, beside the jitted JAX model, at 256x320
and 256x832, batch 1 and 8, with each low-precision graph's depth against float32's.

What is timed: one ``session.run`` / one jitted call on frames already in memory (inference only:
no decoding, resizing or copies to disk), median over the iterations after warm-up. The ONNX
Runtime sessions are timed interleaved (a round runs each once, in turn) with intra-op thread
spinning off: spinning threads of one session slow the others in the same process. The graphs
are made as ``tools/export_onnx.py --dynamic-batch --int8 ... --fp16`` makes them, from a
**trained** checkpoint (``--checkpoint``, default the default run's ``runs/default``: int8 error
depends on the weights, so it is measured on those users ship), calibrated on 32 frames of
``--calibration`` (default the built-in synthetic dataset) and checked on 16 held-out ones
(its validation scenes): AbsRel and δ1 against float32 depth, AbsRel against GT. The int8
``tensorrt`` graph is for TensorRT; its ONNX Runtime time is listed for completeness (ORT runs
its float-output Q/DQ form unfused). FLOPs: ≈ 13.7 GFLOP at 256x320 and ≈ 35.7 GFLOP at 256x832
per image; the peak is ``tools/benchlib/common.py``'s float32 matmul measurement.

Used by the ``tools/bench.py`` dispatcher (``tools/bench.py onnx [--quick] [--profile]``);
``--quick`` runs 64x96, batch 1 and 2, two iterations, on random weights when no checkpoint is
given and a tiny generated dataset: it only checks that the code runs.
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


PRECISIONS = ("fp32", "int8_cpu", "int8_tensorrt", "fp16")
DEFAULT_CHECKPOINT = "runs/default"


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", default=None, metavar="DIR",
                   help=f"trained DepthNet checkpoint or workdir (default {DEFAULT_CHECKPOINT}, the default run's; "
                        "--quick without it uses random weights)")
    p.add_argument("--calibration", default=None, metavar="PATH",
                   help="int8 calibration and check frames (default: the built-in synthetic dataset)")
    p.add_argument("--precisions", default=",".join(PRECISIONS),
                   help=f"comma-separated subset of {','.join(PRECISIONS)} (default all)")
    p.add_argument("--profile", action="store_true", help="also print ONNX Runtime's per-op-type time share")
    p.add_argument("--int8-variants", action="store_true",
                   help="also time and check the variants of the cpu preset that its choices were made against "
                        "(first size, batch 1), each with its depth error under ORT's fused kernels and with "
                        "Q/DQ computed exactly")


def int8_variants() -> dict:
    """name → (preset, nodes kept float, calibration method): the cpu preset with its choices
    undone one at a time, then the alternatives tried against it."""
    import dataclasses

    from borejax.export import quantize

    cpu = quantize.PRESETS["cpu"]
    plain = dataclasses.replace(cpu, reduce_range=False, float_output_ops=())
    return {
        "int8 u8s8, all quantized": (dataclasses.replace(plain, activation_matmuls=True), [], "minmax"),
        "int8 s8s8, all quantized": (dataclasses.replace(plain, activation_type="int8", activation_symmetric=True,
                                                         activation_matmuls=True), [], "minmax"),
        "+ 7-bit weights": (dataclasses.replace(cpu, float_output_ops=(), activation_matmuls=True), [], "minmax"),
        "+ float tail": (dataclasses.replace(cpu, float_output_ops=(), activation_matmuls=True), None, "minmax"),
        "+ float attention products": (dataclasses.replace(cpu, float_output_ops=()), None, "minmax"),
        "cpu, residual Adds in int8 too": (dataclasses.replace(cpu, op_types=("Conv", "MatMul", "Add")), None, "minmax"),
        "cpu, percentile calibration": (cpu, None, "percentile"),
        "cpu, entropy calibration": (cpu, None, "entropy"),
    }


def _variables(args, quick: bool):
    from borejax.infer import UserError, load_depthnet

    ckpt = getattr(args, "checkpoint", None)
    if ckpt is None and quick:
        import jax
        import numpy as np

        from borejax.models import DepthNet

        shapes = jax.eval_shape(DepthNet().init, jax.random.PRNGKey(0), jax.numpy.zeros((1, 64, 64, 3)))
        rng = np.random.default_rng(0)
        variables = jax.tree.map(lambda s: (0.05 * rng.standard_normal(s.shape)).astype(np.float32), shapes)
        variables["batch_stats"] = jax.tree.map(lambda a: np.abs(a) + 1.0, variables["batch_stats"])
        return "mpvit_tiny", variables, "random weights (--quick)"
    ckpt = ckpt or DEFAULT_CHECKPOINT
    try:
        _, variables, meta = load_depthnet(ckpt)
    except UserError as exc:
        raise SystemExit(f"error: {exc} (train one with `python -m borejax.train`, or pass --checkpoint)") from None
    return meta.get("encoder", "mpvit_tiny"), variables, f"checkpoint {ckpt}"


def _calibration_root(args, quick: bool, tmp: str) -> str:
    if getattr(args, "calibration", None):
        return args.calibration
    from borejax.data import synthetic

    if quick:
        cfg = synthetic.SyntheticConfig(scenes=1, val_scenes=1, test_scenes=0, frames=6, height=64, width=96)
        return str(synthetic.generate(pathlib.Path(tmp) / "synthetic", cfg, workers=1, progress=False))
    return str(synthetic.ensure_default_dataset())


def _interleaved(fns: dict, iters: int, warmup: int) -> dict[str, list[float]]:
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(iters):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return times


def run(args=None) -> dict:
    import jax
    import numpy as np

    from borejax import ops
    from borejax.export import graph as graph_opt
    from borejax.export import onnx as bx_onnx
    from borejax.export import quantize
    from borejax.infer import depth_forward
    from borejax.models import DepthNet

    quick = bool(args) if isinstance(args, bool) else bool(getattr(args, "quick", False))
    profile = bool(getattr(args, "profile", False))
    precisions = [p.strip() for p in (getattr(args, "precisions", None) or ",".join(PRECISIONS)).split(",") if p.strip()]
    unknown = set(precisions) - set(PRECISIONS)
    if unknown or "fp32" not in precisions:
        raise SystemExit(f"error: --precisions {','.join(precisions)}: a subset of {','.join(PRECISIONS)} with fp32")
    sizes = ((64, 96),) if quick else SIZES
    batches = (1, 2) if quick else BATCHES
    peak, peak_src = peak_gflops()
    encoder, variables, weights = _variables(args, quick)
    model = DepthNet(encoder=encoder, ops=ops.for_backend())  # the JAX rows: as borejax-infer runs
    rows: list[dict] = []
    tmp_dir = tempfile.TemporaryDirectory(prefix="borejax-bench-onnx-")
    calibration = _calibration_root(args, quick, tmp_dir.name)
    for height, width in sizes:
        fn = bx_onnx.depth_graph_fn(model, variables)
        t0 = time.perf_counter()
        fp32 = graph_opt.optimize(bx_onnx.trace_onnx(fn, (1, 3, height, width), dynamic_batch=True, optimize=False))
        bx_onnx.set_io_shapes(fp32, "N", height, width)
        export_s = time.perf_counter() - t0
        frames = quantize.frames_for_quantization(calibration, height, width,
                                                  calibration_frames=4 if quick else 32, check_frames=2 if quick else 16)
        graphs, made_s, acc = {"fp32": fp32}, {"fp32": export_s}, {}
        for name in precisions[1:]:
            t0 = time.perf_counter()
            if name == "fp16":
                graphs[name] = bx_onnx.to_float16(fp32)
                level = "all"
            else:
                preset = name.split("_", 1)[1]
                graphs[name] = quantize.quantize_int8(fp32, frames.calibration, preset, progress=False)
                level = quantize.PRESETS[preset].check_level
            made_s[name] = time.perf_counter() - t0
            acc[name] = quantize.accuracy(graphs[name], fp32, frames, level=level, threads=THREADS)
        variants = []
        if getattr(args, "int8_variants", False) and (height, width) == sizes[0]:
            for name, (preset, exclude, method) in int8_variants().items():
                t0 = time.perf_counter()
                graphs[name] = quantize.quantize_int8(fp32, frames.calibration, preset, exclude=exclude,
                                                      method=method, progress=False)
                made_s[name] = time.perf_counter() - t0
                acc[name] = quantize.accuracy(graphs[name], fp32, frames, level="all", threads=THREADS)
                exact = quantize.accuracy(graphs[name], fp32, frames, level="basic", threads=THREADS)
                acc[name]["exact_qdq_abs_rel"] = exact["vs_fp32"]["abs_rel"]
                variants.append(name)
        gt_fp32 = next((a["vs_gt"]["fp32"]["abs_rel"] for a in acc.values() if "vs_gt" in a), None)
        sessions = {k: bx_onnx.ort_session(g, threads=THREADS, spinning=False) for k, g in graphs.items()}
        for batch in batches:
            iters, warmup = (2, 1) if quick else ((10, 2) if batch == 1 else (5, 1))
            reps = -(-batch // len(frames.check))
            image = np.ascontiguousarray(np.concatenate([frames.check] * reps)[:batch])
            feed = {bx_onnx.INPUT_NAME: image}
            timed = {k: s for k, s in sessions.items() if batch == batches[0] or k not in variants}
            times = _interleaved({k: (lambda s=s: s.run(None, feed)) for k, s in timed.items()}, iters, warmup)
            nhwc = np.ascontiguousarray(image.transpose(0, 2, 3, 1))
            fwd = depth_forward()
            t0 = time.perf_counter()
            jax.block_until_ready(fwd(model, variables, nhwc))
            compile_s = time.perf_counter() - t0
            times["jax_jit"] = _time(lambda: jax.block_until_ready(fwd(model, variables, nhwc)), iters, warmup)
            gflop = gflop_per_image(height, width) * batch
            fp32_med = statistics.median(times["fp32"])
            for name, t in times.items():
                med = statistics.median(t)
                a = acc.get(name, {})
                row = {
                    "benchmark": "onnx.depthnet." + ("jax_jit" if name == "jax_jit" else "onnxruntime"),
                    "precision": "fp32" if name == "jax_jit" else name,
                    "size": f"{height}x{width}", "batch": batch,
                    "config": (f"XLA {jax.devices()[0].platform}" if name == "jax_jit" else
                               f"intra_op_num_threads={THREADS}, spinning off, interleaved"),
                    "value": round(1000 * med, 2), "unit": "ms/batch (median)",
                    "min_ms": round(1000 * min(t), 2),
                    "speedup_vs_fp32_ort": round(fp32_med / med, 3),
                    "abs_rel_vs_fp32": a.get("vs_fp32", {}).get("abs_rel"),
                    "delta1_vs_fp32": a.get("vs_fp32", {}).get("delta1"),
                    "gt_abs_rel": a["vs_gt"]["copy"]["abs_rel"] if "vs_gt" in a else (gt_fp32 if name in ("fp32", "jax_jit") else None),
                    "gflop": round(gflop, 2), "roofline_fraction": round(gflop / med / peak, 3),
                    "peak_gflops": round(peak, 1), "peak_source": peak_src, "iters": iters, "weights": weights,
                    "calibration": frames.source, "check_frames": len(frames.check),
                    "exact_qdq_abs_rel": a.get("exact_qdq_abs_rel"),
                }
                if name == "jax_jit":
                    row["compile_s"] = round(compile_s, 1)
                elif batch == batches[0] and name in made_s:
                    row["made_s"] = round(made_s[name], 1)
                rows.append(row)
        if profile:
            for name, g in graphs.items():
                share = profile_op_types(lambda g=g, **kw: bx_onnx.ort_session(g, threads=THREADS, spinning=False, **kw),
                                         {bx_onnx.INPUT_NAME: frames.check[:1]})
                print(f"ONNX Runtime op-type share, {name}, {height}x{width} batch 1:", file=sys.stderr)
                for op, frac in share[:12]:
                    print(f"  {op:24s} {100 * frac:5.1f}%", file=sys.stderr)
    tmp_dir.cleanup()
    columns = [("size", "size"), ("batch", "batch"), ("benchmark", "engine"), ("precision", "precision"),
               ("value", "ms/batch"), ("speedup_vs_fp32_ort", "vs fp32 ORT"), ("abs_rel_vs_fp32", "AbsRel vs fp32"),
               ("delta1_vs_fp32", "δ1 vs fp32"), ("gt_abs_rel", "AbsRel vs GT"), ("roofline_fraction", "of fp32 peak"),
               ("made_s", "made in, s")]
    if any(r["exact_qdq_abs_rel"] is not None for r in rows):
        columns.insert(7, ("exact_qdq_abs_rel", "AbsRel vs fp32, exact Q/DQ"))
    notes = [f"weights: {weights}; int8 calibrated on {len(frames.calibration)} frames of {calibration}, "
             f"accuracy on {len(frames.check)} held-out frames",
             "int8_tensorrt is checked with exact Q/DQ arithmetic (as TensorRT accumulates in int32), "
             "int8_cpu with ORT's fused int8 kernels of this host"]
    return {"rows": rows, "columns": columns, "notes": notes}


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description="Time DepthNet in ONNX Runtime at fp32 / int8 / fp16 and jitted JAX "
                                "(prefer `tools/bench.py onnx`, which prints a table). Writes no files.")
    p.add_argument("--quick", action="store_true", help="64x96, batch 1 and 2, 2 iterations: only checks that it runs")
    add_arguments(p)
    for row in run(p.parse_args())["rows"]:
        print(row)
