"""Section `run`: the default training run (`python -m borejax.train`), timed from the outside.

Trains into a fresh workdir (or reads a finished one with `--workdir DIR --existing`) and reports,
per stage, the trainer's own figures from `<stage>/done.json`: steps, seconds, the best
validation AbsRel, and the untrained network's and a constant prediction's AbsRel on the same
validation images (the references a result must beat).

  python tools/bench.py run --json benchmarks/run.json          # the default config, fresh workdir
  python tools/bench.py run --workdir runs/default --existing   # a run that has finished
  python tools/bench.py run --config configs/smoke.py --quick   # checks that the section runs
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

DESCRIPTION = "the default training run: wall time, best validation AbsRel, untrained and constant references"
COLUMNS = [
    ("stage", "stage"),
    ("steps", "steps"),
    ("seconds", "seconds"),
    ("abs_rel", "best val AbsRel"),
    ("untrained_abs_rel", "untrained AbsRel"),
    ("constant_abs_rel", "constant AbsRel"),
]
STAGES = ("teacher", "stage1", "stage2")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="training config (default: the trainer's default; "
                        "--quick: configs/smoke.py)")
    parser.add_argument("--workdir", type=pathlib.Path, default=None,
                        help="workdir to train into (default: a fresh temporary folder, removed afterwards)")
    parser.add_argument("--existing", action="store_true", help="do not train: read the finished --workdir")
    parser.add_argument("--warm-cache", action="store_true",
                        help="use the user's compilation cache (default: an empty one, as a first run meets)")


def stage_rows(workdir: pathlib.Path) -> list[dict]:
    """One row per finished stage of `workdir`, from its done.json."""
    rows = []
    for stage in STAGES:
        done = workdir / stage / "done.json"
        if not done.is_file():
            continue
        d = json.loads(done.read_text())
        metric = d.get("best_metric_name")
        rows.append({
            "stage": stage,
            "steps": d.get("steps"),
            "seconds": round(d["seconds_this_run"], 1) if d.get("seconds_this_run") is not None else None,
            "abs_rel": d.get("best_metric") if metric == "abs_rel" else None,
            "untrained_abs_rel": (d.get("untrained_val") or {}).get("abs_rel"),
            "constant_abs_rel": (d.get("constant_val") or {}).get("abs_rel"),
        })
    return rows


def run(args: argparse.Namespace) -> dict:
    config = args.config or ("configs/smoke.py" if args.quick else None)
    notes = []
    if args.existing:
        if args.workdir is None:
            raise SystemExit("bench run: --existing needs --workdir DIR (a finished training run)")
        workdir, wall = args.workdir, None
    else:
        tmp = tempfile.TemporaryDirectory(prefix="borejax_bench_run_")
        env = dict(os.environ)
        if not args.warm_cache:
            env.pop("JAX_COMPILATION_CACHE_DIR", None)  # JAX's own variable would win over ours
            env["BOREJAX_JAX_CACHE"] = str(pathlib.Path(tmp.name) / "jax_cache")
        if args.workdir is None:
            workdir = pathlib.Path(tmp.name) / "run"
        else:
            workdir = args.workdir
            if workdir.exists() and any(workdir.iterdir()):
                raise SystemExit(f"bench run: --workdir {workdir} is not empty (a run there would resume; "
                                 "use --existing to read it)")
        cmd = [sys.executable, "-m", "borejax.train", "--workdir", str(workdir)]
        if config:
            cmd[3:3] = ["--config", config]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, env=env)
        wall = time.perf_counter() - t0
        notes.append(f"`{' '.join(cmd[1:])}`: {wall:.0f} s wall, "
                     + ("the user's compilation cache" if args.warm_cache else "an empty compilation cache (every "
                        "step compiled, as on a first run)") + "; the dataset as cached (rendered on first use)")
    rows = stage_rows(workdir)
    if not rows:
        raise SystemExit(f"bench run: no finished stage (<stage>/done.json) under {workdir}")
    total = sum(r["seconds"] or 0 for r in rows)
    rows.append({"stage": "all", "steps": sum(r["steps"] or 0 for r in rows), "seconds": round(wall or total, 1)})
    if not args.existing:
        tmp.cleanup()
    notes.append("seconds per stage: the trainer's own count (done.json seconds_this_run); 'all': wall time of "
                 "the command when this section ran it, else the sum of the stages")
    return {"rows": rows, "columns": COLUMNS, "notes": notes, "config": config or "default",
            "workdir": str(workdir)}
