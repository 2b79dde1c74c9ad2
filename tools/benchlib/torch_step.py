"""Section `torch`: the stage-2 train step written in PyTorch (tests/reference: the official
networks, the same losses and Adam) against borejax's jitted step, on this machine, in one run.

  python tools/bench.py torch                       # 256x320 and 128x160, batch 4, 3 frames
  python tools/bench.py torch --sizes 128x160 --rounds 2 --iters 3
  python tools/bench.py torch --torch-malloc both   # PyTorch under glibc's malloc and under jemalloc

Each measurement is a fresh subprocess; per round and size, borejax's step (the `train`
section's measurement) and then PyTorch's, so the two alternate and a drift of the host's speed
shows as a difference between rounds, not between implementations. Needs the `torch` extra.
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

DESCRIPTION = "stage-2 train step in PyTorch (tests/reference) against borejax's, alternating subprocesses"
COLUMNS = [
    ("round", "round"),
    ("size", "input HxW"),
    ("impl", "step"),
    ("median_s", "median s/step"),
    ("min_s", "min s/step"),
    ("images_per_s", "target images/s"),
    ("iters", "steps timed"),
    ("first_s", "first step s"),
    ("compile_s", "compile s"),
    ("peak_rss_mb", "peak RSS MB"),
    ("threads", "threads"),
    ("speedup", "PyTorch s / borejax s"),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="256x320,128x160", help="comma-separated HxW (default: 256x320,128x160)")
    parser.add_argument("--batch", type=int, default=4, help="batch size (default: 4; 3 frames per sample)")
    parser.add_argument("--iters", type=int, default=4, help="timed steps after 1 warm-up (default: 4; --quick: 1)")
    parser.add_argument("--rounds", type=int, default=1, help="borejax/PyTorch pairs per size (default: 1)")
    parser.add_argument("--only", choices=("both", "torch"), default="both",
                        help="'torch': PyTorch's rows only (default: both)")
    parser.add_argument("--torch-malloc", choices=("glibc", "jemalloc", "both"), default="glibc",
                        help="PyTorch's malloc: glibc's (how PyTorch runs unless its user preloads another), "
                             "jemalloc (as borejax runs), or a row for each (default: glibc)")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)  # internal: one PyTorch measurement


def measure(size: str, batch: int, iters: int) -> dict:
    """One PyTorch measurement in this process: build the step and time it."""
    import numpy as np
    import torch

    from tests.reference import step as torch_step

    h, w = (int(v) for v in size.split("x"))
    step, data = torch_step.build(h, w, batch)
    times = []
    t0 = time.perf_counter()
    m = step(data)  # the first step: allocation and oneDNN's kernel choices
    first = time.perf_counter() - t0
    for _ in range(iters):
        t0 = time.perf_counter()
        m = step(data)
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return {"size": size, "batch": batch, "impl": f"PyTorch {torch.__version__} (eager, {hostmem.allocator()})",
            "median_s": round(med, 3), "min_s": round(min(times), 3), "images_per_s": round(batch / med, 2),
            "iters": iters, "first_s": round(first, 1),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "threads": torch.get_num_threads(), "loss": m["loss"]}


def _subprocess(cmd: list[str], env: dict, what: str) -> dict | None:
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    line = [x for x in res.stdout.splitlines() if x.startswith("RESULT ")]
    if res.returncode != 0 or not line:
        why = "killed by signal %d (out of memory?)" % -res.returncode if res.returncode < 0 else \
            f"exit status {res.returncode}"
        print(f"bench torch: {what} failed ({why}):\n{res.stderr[-3000:]}", file=sys.stderr, flush=True)
        return None
    return json.loads(line[-1][len("RESULT "):])


def malloc_environments(environ, jemalloc: str | None | bool = True) -> dict[str, dict]:
    """The subprocess environments by malloc name. "jemalloc": as `python -m borejax.train` runs
    (hostmem.restart_environ; `jemalloc` as there). "glibc": `environ` without LD_PRELOAD and
    MALLOC_CONF, so nothing is preloaded; glibc's own tunables stay as they are."""
    environ = dict(environ)
    return {"jemalloc": hostmem.restart_environ(environ, jemalloc=jemalloc) or environ,
            "glibc": {k: v for k, v in environ.items() if k not in ("LD_PRELOAD", "MALLOC_CONF")}}


def run(args) -> dict:
    if args.one:
        print("RESULT " + json.dumps(measure(args.one, args.batch, args.iters)), flush=True)
        sys.exit(0)
    iters = 1 if args.quick else args.iters
    sizes = ["64x96"] if args.quick else args.sizes.split(",")
    bench = os.path.join(os.path.dirname(os.path.dirname(__file__)), "bench.py")
    envs = malloc_environments(os.environ)
    jemalloc_env = envs["jemalloc"]
    mallocs = ("glibc", "jemalloc") if args.torch_malloc == "both" else (args.torch_malloc,)
    rows = []
    for rnd in range(1, args.rounds + 1):
        for size in sizes:
            pair = {}
            if args.only == "both":
                row = _subprocess([sys.executable, bench, "train", "--one", size, "--batch", str(args.batch),
                                   "--iters", str(iters)], jemalloc_env, f"borejax {size}")
                if row is not None:
                    row = {k: row[k] for k in ("size", "batch", "median_s", "min_s", "images_per_s", "iters",
                                               "compile_s", "peak_rss_mb", "loss")}
                    pair["borejax"] = row | {"impl": "borejax (jit)", "first_s": None, "threads": None}
            for malloc in mallocs:
                row = _subprocess([sys.executable, bench, "torch", "--one", size, "--batch", str(args.batch),
                                   "--iters", str(iters)], envs[malloc], f"PyTorch {size} ({malloc})")
                if row is not None:
                    if "borejax" in pair:
                        row["speedup"] = round(row["median_s"] / pair["borejax"]["median_s"], 2)
                    pair["torch " + malloc] = row
            for row in pair.values():
                rows.append({"round": rnd, **row})
    notes = ["Each row is a fresh process. borejax's row is the `train` section's measurement (its first, "
             "compiling call is not timed: 'compile s' is its cold compile); PyTorch's first step "
             "is reported apart and not in the median.",
             "The PyTorch step (tests/reference/step.py) is checked against borejax's by "
             "tests/test_torchref_step.py: same loss, gradient norm and Adam update from the same weights.",
             "PyTorch runs under glibc's malloc unless --torch-malloc says otherwise; borejax's step under "
             "jemalloc when the system has it, as `python -m borejax.train` runs (borejax/hostmem.py)."]
    return {"rows": rows, "columns": COLUMNS, "notes": notes}
