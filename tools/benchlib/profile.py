"""Section `profile`: where the stage-2 train step's CPU time goes — per HLO op, per op kind and
per part of the networks, with the FLOP rate of every matmul and convolution.

  python tools/bench.py profile                      # 128x160, batch 4, 1 traced step
  python tools/bench.py profile --size 256x320 --top 40 --json prof.json

How the time is counted. `jax.profiler.trace` records an event for each HLO op on XLA's worker
threads. An op that XLA:CPU splits into thread-pool tasks (dots, convolutions, large fusions)
gets an event only for the part its calling thread runs, and an `end: NAME` event when its last
task is done; the rest of its work shows up as anonymous task regions (ThreadpoolListener
Start/StopRegion) on both threads. Summing the op events alone therefore misses most of the
step. Here every op keeps its own events' time, and the rest of
each task region is charged to the split ops in flight at the region's midpoint (evenly, when
several are: ops that overlap, such as the teacher's forward beside the DepthNet's, share
their tasks' time). The shares are of the worker threads' total time, which on this 2-core
machine kind is close to twice the wall time.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import heapq
import json
import math
import os
import re
import tempfile
import time

DESCRIPTION = ("stage-2 train step, traced: CPU time per op kind and per network part, with the GFLOP/s "
               "of its matmuls and convolutions")
COLUMNS = [
    ("group", "network / direction / part"),
    ("thread_ms", "thread ms/step"),
    ("share_pct", "% of thread time"),
    ("dot_conv_ms", "of which dot+conv ms"),
    ("gflop", "dot+conv GFLOP"),
    ("gflops_per_core", "dot+conv GFLOP/s per thread"),
]

_REGION_START, _REGION_STOP = "ThreadpoolListener::StartRegion", "ThreadpoolListener::StopRegion"
_WRAPPER = "ThunkExecutor::Execute"
_NETS = ("DepthNet", "PoseNet", "SegNet")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", default="128x160", help="input HxW (default: 128x160; --quick: 64x96)")
    parser.add_argument("--batch", type=int, default=4, help="batch size (default: 4; 3 frames per sample)")
    parser.add_argument("--steps", type=int, default=1,
                        help="steps traced after 2 untraced ones (default: 1; the profiler drops events past "
                             "about a million, which two 256x320 steps exceed — the notes give the coverage)")
    parser.add_argument("--encoder", default="mpvit_tiny", help="DepthNet and teacher encoder family (default: mpvit_tiny)")
    parser.add_argument("--top", type=int, default=30, help="rows of the per-part table (default: 30)")
    parser.add_argument("--trace-dir", default=None,
                        help="keep the trace here, for TensorBoard or Perfetto (default: a temporary folder)")


def hlo_ops(hlo_text: str) -> dict[str, dict]:
    """Per instruction of the compiled module: its op_name metadata and, for dots and
    convolutions, its FLOPs (2 per multiply-add)."""
    shapes = {m.group(1): [int(x) for x in m.group(2).split(",") if x]
              for m in re.finditer(r"%([\w.\-]+) = \w+\[([\d,]*)\]", hlo_text)}
    for m in re.finditer(r"([\w.\-]+): \w+\[([\d,]*)\]", hlo_text):  # computation parameters
        shapes.setdefault(m.group(1), [int(x) for x in m.group(2).split(",") if x])
    ops = {}
    for line in hlo_text.splitlines():
        m = re.match(r"\s+(?:ROOT )?%([\w.\-]+) = \w+\[([\d,]*)\]\S* (\w[\w\-]*)\((.*)", line)
        if not m:
            continue
        name, out, kind, rest = m.groups()
        op = re.search(r'op_name="([^"]*)"', rest)
        flops = 0.0
        operands = re.findall(r"%([\w.\-]+)", rest.split(")", 1)[0])
        n_out = math.prod(int(x) for x in out.split(",") if x)
        if kind == "dot" and operands:
            dims = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", rest)
            lhs = shapes.get(operands[0], [])
            if dims and lhs:
                flops = 2.0 * n_out * math.prod(lhs[int(i)] for i in dims.group(1).split(",") if i)
        elif kind == "convolution" and len(operands) > 1:
            labels = re.search(r"dim_labels=\w+_(\w+)->", rest)
            kernel = shapes.get(operands[1], [])
            if labels and kernel:
                # each output element is one dot over the kernel's window and input features
                flops = 2.0 * n_out * math.prod(kernel) / kernel[labels.group(1).index("o")]
        ops[name] = {"op_name": op.group(1) if op else "", "kind": kind, "flops": flops}
    return ops


def thread_time(events: list[dict], thread_names: dict) -> tuple[dict[str, float], float, float]:
    """(microseconds per op name, unattributed task microseconds, worker threads' span sum)."""
    workers = {k for k, v in thread_names.items() if "Eigen" in str(v)}
    evs = sorted((e for e in events if e.get("ph") == "X" and (e["pid"], e["tid"]) in workers),
                 key=lambda e: e["ts"])
    if not evs:
        raise RuntimeError("the trace has no events on XLA's worker threads (thread names with 'Eigen')")
    async_names = {e["name"][5:] for e in evs if e["name"].startswith("end: ")}
    in_flight, started = [], {}
    for e in evs:
        name = e["name"]
        if name.startswith("end: "):
            if name[5:] in started:
                in_flight.append((started.pop(name[5:]), e["ts"] + e["dur"], name[5:]))
        elif name in async_names:
            started[name] = e["ts"]
    per_op: dict[str, float] = collections.defaultdict(float)
    regions, span = [], 0.0
    for tid in {(e["pid"], e["tid"]) for e in evs}:
        mine = [e for e in evs if (e["pid"], e["tid"]) == tid]
        span += max(e["ts"] + e["dur"] for e in mine) - mine[0]["ts"]
        # an op's own event: all of a plain op, and the calling thread's share of an async one
        own = [(e["ts"], e["ts"] + e["dur"], e["name"]) for e in mine
               if e["dur"] > 0 and not e["name"].startswith(("end: ", "Threadpool")) and e["name"] != _WRAPPER]
        for a, b, name in own:
            per_op[name] += b - a
        j, opened = 0, None
        for e in mine:
            if e["name"] == _REGION_START:
                opened = e["ts"]
            elif e["name"] == _REGION_STOP and opened is not None:
                a, b, opened = opened, e["ts"], None
                while j < len(own) and own[j][1] <= a:
                    j += 1
                nested = sum(min(b, o[1]) - max(a, o[0]) for o in own[j:j + 64] if o[0] < b and o[1] > a)
                if b - a - nested > 0:
                    regions.append(((a + b) / 2, b - a - nested))
    # sweep the regions' midpoints over the async ops' [start, end] intervals
    regions.sort()
    in_flight.sort()
    active, ends, k, unattributed = {}, [], 0, 0.0
    for mid, dur in regions:
        while k < len(in_flight) and in_flight[k][0] <= mid:
            active[k] = in_flight[k][2]
            heapq.heappush(ends, (in_flight[k][1], k))
            k += 1
        while ends and ends[0][0] < mid:
            active.pop(heapq.heappop(ends)[1], None)
        if active:
            for name in active.values():
                per_op[name] += dur / len(active)
        else:
            unattributed += dur
    return per_op, unattributed, span


def group_of(op_name: str, part_depth: int = 1) -> str:
    """'DepthNet backward decoder/upconvs3_3' from an op_name such as
    'jit(step)/transpose(jvp(DepthNet))/DepthNet.decode/decoder/upconvs3_3/conv/conv/...'."""
    if not op_name:
        return "no op_name (copies and fusions XLA made)"
    net = next((n for n in _NETS if n in op_name), None)
    direction = "backward" if "transpose(" in op_name else "forward"
    if net is None:
        return f"losses+Adam {direction}"
    parts = [p for p in op_name.split("/")[1:]
             if not re.match(r"(jvp|transpose|vmap|checkpoint|remat|pjit)\(|\w+\.(encode|decode|__call__)$", p)
             and p not in _NETS]
    if parts and parts[0] in ("encoder", "decoder") and len(parts) > 1 and parts[1] == "encoder":
        parts = parts[1:]  # PoseNet's encoder/encoder/...
    keep = parts[:1 + part_depth] if parts and parts[0] in ("encoder", "decoder") else parts[:part_depth]
    return f"{net} {direction} {'/'.join(keep)}"


def summarize(per_op: dict[str, float], ops: dict[str, dict], steps: int, total_us: float, top: int):
    by_kind = collections.defaultdict(float)
    groups = collections.defaultdict(lambda: [0.0, 0.0, 0.0])
    for name, us in per_op.items():
        info = ops.get(name, {"op_name": "", "kind": "?", "flops": 0.0})
        by_kind[re.sub(r"\.\d+$", "", name)] += us
        g = groups[group_of(info["op_name"])]
        g[0] += us
        if info["kind"] in ("dot", "convolution"):
            g[1] += us
            g[2] += info["flops"]
    rows = []
    for key, (us, dc_us, flops) in sorted(groups.items(), key=lambda kv: -kv[1][0])[:top]:
        rows.append({"group": key, "thread_ms": round(us / steps / 1e3, 1),
                     "share_pct": round(100 * us / total_us, 2),
                     "dot_conv_ms": round(dc_us / steps / 1e3, 1), "gflop": round(flops / 1e9, 2),
                     "gflops_per_core": round(flops / (dc_us / steps * 1e-6) / 1e9, 1) if dc_us else None})
    kinds = [{"op kind": k, "thread ms/step": round(v / steps / 1e3, 1), "%": round(100 * v / total_us, 2)}
             for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])[:15]]
    return rows, kinds


def run(args) -> dict:
    from borejax import hostmem

    hostmem.restart_for_xla_memory()  # jemalloc, as `python -m borejax.train` runs (execve; no-op once done)
    import jax

    from benchlib import train as train_bench

    size = "64x96" if args.quick else args.size
    step, state, dev_batch, key, teacher_vars = train_bench.build(size, args.batch, args.encoder)
    compiled = step._fn.lower(state, dev_batch, key, teacher_vars).compile()
    hlo_text = compiled.as_text()
    ops = hlo_ops(hlo_text)
    for i in range(2):  # the first calls pay for first-touch page faults
        state, m = compiled(state, dev_batch, jax.random.fold_in(key, i), teacher_vars)
        jax.block_until_ready(m)
    trace_dir = args.trace_dir or tempfile.mkdtemp(prefix="borejax-profile-")
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        t0 = time.perf_counter()  # inside: writing the trace out on exit is not the step's time
        for i in range(args.steps):
            state, m = compiled(state, dev_batch, jax.random.fold_in(key, 10 + i), teacher_vars)
            jax.block_until_ready(m)
        wall = (time.perf_counter() - t0) / args.steps
    with open(os.path.join(trace_dir, "step.hlo.txt"), "w") as f:  # the op names the trace refers to
        f.write(hlo_text)
    files = sorted(glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True))
    if not files:
        raise RuntimeError(f"no perfetto_trace.json.gz under {trace_dir}")
    with gzip.open(files[-1]) as f:  # the newest: a kept --trace-dir may hold older runs
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {(e["pid"], e["tid"]): e.get("args", {}).get("name") for e in events
             if e.get("ph") == "M" and e.get("name") == "thread_name"}
    per_op, unattributed, span = thread_time(events, names)
    total = sum(per_op.values()) + unattributed
    rows, kinds = summarize(per_op, ops, args.steps, total, args.top)
    dc_us = sum(us for n, us in per_op.items() if ops.get(n, {}).get("kind") in ("dot", "convolution"))
    dc_flops = sum(o["flops"] for o in ops.values())
    n_workers = sum(1 for v in names.values() if "Eigen" in str(v))
    coverage = span * 1e-6 / (n_workers * wall * args.steps)  # span in microseconds
    notes = [
        f"{size}, batch {args.batch}: {wall:.2f} s per traced step (wall). XLA's {n_workers} worker threads: "
        f"{total / args.steps / 1e6:.2f} s of op and task time per step, {100 * total / span:.1f}% of the span of "
        f"their events; {100 * unattributed / total:.2f}% of it in task regions with no op in flight.",
        f"The worker threads' events span {100 * coverage:.0f}% of the traced wall time"
        + (" — fewer steps, or a smaller size, if that is well under 100% (dropped events)." if coverage < 0.9
           else "."),
        f"Dots and convolutions: {100 * dc_us / total:.1f}% of the thread time, {dc_flops / 1e9:.1f} GFLOP per "
        f"step, {dc_flops / (dc_us / args.steps * 1e-6) / 1e9:.1f} GFLOP/s per thread on average.",
        "By op kind: " + "; ".join(f"{k['op kind']} {k['%']}%" for k in kinds[:10]) + ".",
        f"Trace: {files[-1]}; the compiled HLO beside it: {os.path.join(trace_dir, 'step.hlo.txt')}.",
    ]
    top_ops = [{"op": n, "thread_ms": round(us / args.steps / 1e3, 2), "kind": ops.get(n, {}).get("kind"),
                "op_name": ops.get(n, {}).get("op_name"),
                "gflops_per_core": round(ops[n]["flops"] / (us / args.steps * 1e-6) / 1e9, 1)
                if ops.get(n, {}).get("flops") else None}
               for n, us in sorted(per_op.items(), key=lambda kv: -kv[1])[:100]]
    return {"rows": rows, "columns": COLUMNS, "notes": notes, "op_kinds": kinds, "top_ops": top_ops,
            "wall_s_per_step": wall}
