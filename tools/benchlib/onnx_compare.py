"""ONNX files against each other: ONNX Runtime CPU latency of each, timed interleaved in one
process, with the ratio to the first file and the depth difference from it.

  python tools/bench.py onnx-compare OLD.onnx NEW.onnx [--threads 2] [--rounds 30] --json out.json

What is timed: one ``session.run`` on one random frame already in memory (the files' input shape,
a symbolic batch taken as ``--batch``), each session at ONNX Runtime's default level with
``--threads`` intra-op threads and spinning off. A round runs every file once, the order
alternating from round to round, so that drift of a shared host (other work, clocks) falls on
all files alike; the median and the spread (interquartile range) are over the rounds after
``--warmup``. The files must take the same input (``image``) and give the same output.
"""

from __future__ import annotations

import pathlib
import statistics
import sys
import time

_HERE = pathlib.Path(__file__).resolve().parent
if str(_HERE.parents[1]) not in sys.path:
    sys.path.insert(0, str(_HERE.parents[1]))

DESCRIPTION = "ONNX files against each other in ONNX Runtime, interleaved in one process (latency ratio, depth diff)"


def add_arguments(p) -> None:
    p.add_argument("files", nargs="+", type=pathlib.Path, metavar="FILE.onnx",
                   help="graphs to compare; the first is the reference of the ratios")
    p.add_argument("--threads", type=int, default=2, help="intra-op threads per session (default 2)")
    p.add_argument("--rounds", type=int, default=30, help="timed rounds, each running every file once (default 30)")
    p.add_argument("--warmup", type=int, default=3, help="untimed rounds first (default 3)")
    p.add_argument("--batch", type=int, default=1, help="batch for a symbolic batch dimension (default 1)")


def interleaved(fns: dict, rounds: int, warmup: int) -> dict:
    """Seconds per call of each function in `fns`: a round calls every one once, in an order that
    alternates from round to round, so that drift of a shared host falls on all of them alike."""
    keys = list(fns)
    times: dict = {k: [] for k in keys}
    for r in range(warmup + rounds):
        for k in (keys if r % 2 == 0 else keys[::-1]):
            t0 = time.perf_counter()
            fns[k]()
            if r >= warmup:
                times[k].append(time.perf_counter() - t0)
    return times


def _input_shape(sess, batch: int) -> list[int]:
    shape = sess.get_inputs()[0].shape
    return [d if isinstance(d, int) else batch for d in shape]


def run(args) -> dict:
    import numpy as np

    from borejax.export import onnx as bx_onnx

    files = list(args.files)
    if len(files) < 2:
        raise SystemExit("error: onnx-compare needs at least two .onnx files")
    for f in files:
        if not f.is_file():
            raise SystemExit(f"error: {f}: no such file")
    rounds, warmup = (3, 1) if args.quick else (args.rounds, args.warmup)
    sessions = [bx_onnx.ort_session(f, threads=args.threads, spinning=False) for f in files]
    shapes = {tuple(_input_shape(s, args.batch)) for s in sessions}
    if len(shapes) != 1:
        raise SystemExit(f"error: the files take different input shapes {sorted(shapes)}")
    image = np.random.default_rng(0).uniform(0, 1, shapes.pop()).astype(np.float32)
    feed = {sessions[0].get_inputs()[0].name: image}
    outputs = [s.run(None, feed)[0] for s in sessions]
    by_index = interleaved({k: (lambda s=s: s.run(None, feed)) for k, s in enumerate(sessions)}, rounds, warmup)
    times = [by_index[k] for k in range(len(files))]
    ref_med = statistics.median(times[0])
    rows = []
    for f, t, out in zip(files, times, outputs):
        q1, _, q3 = statistics.quantiles(t, n=4) if len(t) > 1 else (t[0], t[0], t[0])
        med = statistics.median(t)
        rows.append({
            "benchmark": "onnx_compare.onnxruntime", "file": str(f), "size": "x".join(map(str, image.shape[2:])),
            "batch": int(image.shape[0]), "nodes": None, "value": round(1000 * med, 2), "unit": "ms (median)",
            "iqr_ms": round(1000 * (q3 - q1), 2), "min_ms": round(1000 * min(t), 2),
            "ratio_vs_first": round(med / ref_med, 4),
            "max_rel_vs_first": bx_onnx.relative_error(out, outputs[0])["max_rel"],
            "config": f"intra_op_num_threads={args.threads}, spinning off, interleaved, level all",
            "rounds": len(t),
        })
    import onnx

    for row, f in zip(rows, files):
        row["nodes"] = len(onnx.load(str(f), load_external_data=False).graph.node)
    columns = [("file", "file"), ("size", "size"), ("batch", "batch"), ("nodes", "nodes"), ("value", "ms (median)"),
               ("iqr_ms", "IQR, ms"), ("min_ms", "min, ms"), ("ratio_vs_first", "time / first's"),
               ("max_rel_vs_first", "max rel depth diff vs first")]
    notes = [f"{len(times[0])} rounds after {warmup} warm-up rounds, order alternating each round; "
             "ratio < 1 is faster than the first file"]
    return {"rows": rows, "columns": columns, "notes": notes}
