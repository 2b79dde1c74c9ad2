"""Section `suite`: how long the test suite takes here — the fast tier (`pytest -m "not slow"`) and
everything (the README's test command, which CI runs), each in a fresh pytest process.

  python tools/bench.py suite --json benchmarks/suite.json
  python tools/bench.py suite --tiers fast --cache warm

Each tier starts from an empty suite compilation cache (`.test-cache/jax`), as CI does on a fresh
clone, unless `--cache warm`: then it finds what earlier runs left, as a developer's second run.
"""

from __future__ import annotations

import argparse
import pathlib
import os
import re
import shlex
import shutil
import subprocess
import sys
import time

DESCRIPTION = "test suite wall time: the fast tier and the whole suite (the README's command)"
COLUMNS = [("tier", "tier"), ("cache", "cache"), ("command", "command"), ("seconds", "seconds"), ("result", "result")]
ROOT = pathlib.Path(__file__).resolve().parents[2]
CACHE = ROOT / ".test-cache" / "jax"  # tests/conftest.py's
TIERS = {
    "fast": ["-m", "pytest", "-q", "-n", "2", "-m", "not slow", "tests"],
    "all": ["-m", "pytest", "-q", "-n", "2", "tests"],
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tiers", default="fast,all", help="comma-separated of fast, all (default: both)")
    parser.add_argument("--cache", choices=("cold", "warm"), default="cold",
                        help="cold: empty the suite's compilation cache before each tier (default); warm: keep it")


def run(args: argparse.Namespace) -> dict:
    tiers = args.tiers.split(",")
    unknown = [t for t in tiers if t not in TIERS]
    if unknown:
        raise SystemExit(f"bench suite: --tiers {args.tiers!r}: unknown tier(s) {unknown}; expected fast, all")
    rows = []
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}  # the suite's own cache
    for tier in tiers:
        if args.cache == "cold":
            shutil.rmtree(CACHE, ignore_errors=True)
        argv = TIERS[tier] + (["tests/test_package.py::test_pyproject_has_ranges_and_the_lock_has_pins"] if args.quick else [])
        if args.quick:
            argv = [a for a in argv if a != "tests"]
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, *argv], cwd=ROOT, env=env, capture_output=True, text=True)
        seconds = time.perf_counter() - t0
        summary = next((ln for ln in reversed(res.stdout.splitlines()) if re.search(r"\d+ (passed|failed)", ln)), "")
        rows.append({"tier": tier, "cache": args.cache, "command": "python " + shlex.join(argv), "seconds": round(seconds, 1),
                     "result": summary.strip("= ") or f"exit status {res.returncode}"})
        if res.returncode != 0:
            print(res.stdout[-3000:], file=sys.stderr)
    return {"rows": rows, "columns": COLUMNS,
            "notes": ["wall time of a fresh pytest process from this checkout, 2 workers; cache cold: an empty "
                      "suite compilation cache, as on a fresh clone; warm: what earlier runs left"]}
