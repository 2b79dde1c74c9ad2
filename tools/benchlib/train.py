"""Section `train`: the real stage-2 train step (DepthNet + PoseNet + frozen teacher + every
stage-2 loss + Adam), jitted as `borejax.train` jits it — step time, images/s, compile time and
peak memory, optionally under several XLA flag sets (each in a fresh subprocess, since XLA reads
its flags once per process).

  python tools/bench.py train                                  # 256x320 and 128x160, batch 4, 3 frames
  python tools/bench.py train --xla-flags "" "--xla_cpu_use_onednn=true"
  BOREJAX_JEMALLOC=0 python tools/bench.py train    # glibc malloc, not jemalloc (borejax/hostmem.py)
  BOREJAX_JEMALLOC=0 BOREJAX_HUGEPAGES=0 python tools/bench.py train   # glibc, 4 KB pages
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

from borejax import hostmem

DESCRIPTION = "stage-2 train step (networks + losses + Adam): step time, images/s, compile time, peak memory"
COLUMNS = [
    ("size", "input HxW"),
    ("batch", "batch"),
    ("xla_flags", "XLA_FLAGS"),
    ("median_s", "median s/step"),
    ("min_s", "min s/step"),
    ("images_per_s", "target images/s"),
    ("iters", "steps timed"),
    ("compile_s", "trace+compile s"),
    ("gflop", "GFLOP/step (XLA)"),
    ("matmul_gflops", "matmul GFLOP/s"),
    ("floor_s", "FLOP floor s"),
    ("over_floor", "step / floor"),
    ("xla_temp_mb", "XLA temp MB"),
    ("peak_rss_mb", "peak RSS MB"),
    ("faults_per_step", "page faults/step"),
    ("malloc", "malloc"),
    ("device", "device"),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="256x320,128x160", help="comma-separated HxW (default: 256x320,128x160)")
    parser.add_argument("--batch", type=int, default=4, help="batch size (default: 4; 3 frames per sample)")
    parser.add_argument("--iters", type=int, default=5, help="timed steps after 1 warm-up (default: 5; --quick: 1)")
    parser.add_argument("--encoder", default="mpvit_tiny", help="DepthNet and teacher encoder family (default: mpvit_tiny)")
    parser.add_argument("--xla-flags", action="append", default=None, metavar="FLAGS",
                        help="an XLA_FLAGS set to compare (repeat the option; one subprocess each; "
                             "default: the environment's). Write --xla-flags=... for values starting with --. "
                             "bench.py adds borejax's CPU defaults to each set, as its programs do, unless "
                             "BOREJAX_XLA_DEFAULTS=0; "
                             "the table shows the flags each row ran with")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)  # internal: one measurement in this process


def build(size: str, batch: int, encoder: str):
    """The stage-2 step as `borejax.train` jits it, on random inputs already on the devices:
    (step, state, batch, key, teacher_vars). `step._fn.lower(state, batch, key, teacher_vars)`
    gives the compiled executable that `step` runs."""
    import jax
    import numpy as np

    from borejax import losses, ops, steps, train
    from borejax.models import SegNet, init_variables

    h, w = (int(v) for v in size.split("x"))
    rng = np.random.default_rng(0)

    class Cfg:  # the fields train.init_depth_pose / make_optimizer read
        class model:
            pass
        class optim:
            b1, b2 = 0.9, 0.999
    Cfg.model.encoder, Cfg.model.init_depth, Cfg.model.init_pose, Cfg.model.fast_cpu_ops = encoder, "", "", True

    key = jax.random.PRNGKey(0)
    depth_net, pose_net, params, stats = train.init_depth_pose(Cfg, 0, h, w)
    teacher = SegNet(num_classes=7, encoder=encoder + ("_mlp4" if encoder == "mpvit_tiny" else ""), ops=ops.for_backend())
    teacher_vars = init_variables(teacher, 1, np.zeros((1, h, w, 3), np.float32), train=False)
    state = steps.TrainState.create(params, stats, train.make_optimizer(1e-4, Cfg))
    step = train.ShardedStep(steps.make_depth_step(depth_net, pose_net, losses.LossWeights(), teacher),
                             train.make_mesh())
    batch = {
        "tgt_img": rng.uniform(0, 1, (batch, h, w, 3)).astype(np.float32),
        "ref_imgs": rng.uniform(0, 1, (batch, 2, h, w, 3)).astype(np.float32),
        "K": np.tile(np.array([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1]], np.float32), (batch, 1, 1)),
        "pseudo_depth": rng.uniform(1, 5, (batch, h, w, 1)).astype(np.float32),
    }
    return step, step.put_replicated(state), step.put_batch(batch), key, step.put_replicated(teacher_vars)


def measure(size: str, batch: int, iters: int, encoder: str) -> dict:
    """One measurement in this process: build, compile and time the step."""
    import jax
    import numpy as np

    from benchlib import common

    step, state, dev_batch, key, teacher_vars = build(size, batch, encoder)
    t0 = time.perf_counter()
    compiled = step._fn.lower(state, dev_batch, key, teacher_vars).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    temp_mb = getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem is not None else float("nan")
    times, faults = [], []
    for i in range(iters + 1):
        t0, f0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        state, m = compiled(state, dev_batch, jax.random.fold_in(key, i), teacher_vars)
        jax.block_until_ready(m)
        if i:  # the first call pays for the executable's first run
            times.append(time.perf_counter() - t0)
            # XLA:CPU allocates the temporaries on every call; glibc maps them afresh (borejax/hostmem.py)
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    med = float(np.median(times))
    # The step's FLOPs at the speed of a large float32 matmul, timed in this process right after
    # the steps: a floor no step on this CPU can beat, and a ratio that carries across hosts.
    flops = common.flops_of(compiled)
    peak = common.matmul_peak_gflops(2048, iters=5)
    floor = flops / 1e9 / peak if flops else float("nan")
    return {"size": size, "batch": batch, "median_s": round(med, 3),
            "min_s": round(min(times), 3), "images_per_s": round(batch / med, 2),
            "iters": iters, "compile_s": round(compile_s, 1),
            "gflop": round(flops / 1e9, 1) if flops else None, "matmul_gflops": round(peak, 1),
            "floor_s": round(floor, 2), "over_floor": round(med / floor, 2),
            "xla_temp_mb": round(temp_mb, 1),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "faults_per_step": int(np.median(faults)),
            "malloc": hostmem.allocator(),
            "device": str(jax.devices()[0].device_kind), "loss": float(m["loss"]),
            # what XLA ran with: the requested set plus what bench.py's program defaults added to it
            "xla_flags": os.environ.get("XLA_FLAGS", "") or "(none)"}


def run(args) -> dict:
    if args.one:
        print("RESULT " + json.dumps(measure(args.one, args.batch, args.iters, args.encoder)), flush=True)
        sys.exit(0)
    iters = 1 if args.quick else args.iters
    sizes = ["64x96"] if args.quick else args.sizes.split(",")
    flag_sets = args.xla_flags if args.xla_flags is not None else [os.environ.get("XLA_FLAGS", "")]
    rows = []
    for flags in flag_sets:
        for size in sizes:
            env = dict(os.environ, XLA_FLAGS=flags)
            env = hostmem.restart_environ(env) or env  # the process `python -m borejax.train` runs as
            cmd = [sys.executable, os.path.join(os.path.dirname(os.path.dirname(__file__)), "bench.py"), "train",
                   "--one", size, "--batch", str(args.batch), "--iters", str(iters), "--encoder", args.encoder]
            res = subprocess.run(cmd, env=env, capture_output=True, text=True)
            line = [x for x in res.stdout.splitlines() if x.startswith("RESULT ")]
            if res.returncode != 0 or not line:
                why = "killed by signal %d (out of memory?)" % -res.returncode if res.returncode < 0 else \
                    f"exit status {res.returncode}"
                # Keep the other rows: a size that does not fit in memory is a result too.
                print(f"bench train: {size} with XLA_FLAGS={flags!r} failed ({why}):\n{res.stderr[-3000:]}",
                      file=sys.stderr, flush=True)
                rows.append({"size": size, "batch": args.batch, "xla_flags": flags or "(none)",
                             "median_s": f"failed: {why}"})
                continue
            row = json.loads(line[-1][len("RESULT "):])
            rows.append(row)
    notes = ["Each row is a fresh process: compile time is a cold compile (no persistent cache).",
             "GFLOP/step is XLA's cost analysis of the compiled step; matmul GFLOP/s is a jitted 2048^3 "
             "float32 matmul timed in the same process; FLOP floor = GFLOP / that rate.",
             "`tools/bench.py torch` times the same step in PyTorch beside this one. Hosts of this machine "
             "kind differ in ISA and speed (machine.cpu_model): compare step / floor across hosts."]
    return {"rows": rows, "columns": COLUMNS, "notes": notes}
