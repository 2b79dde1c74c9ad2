#!/usr/bin/env python
"""borejax benchmarks, one section per subcommand; prints markdown tables, optionally JSON.

  python tools/bench.py model                    # DepthNet latency at 256x320 and 256x832
  python tools/bench.py model --quick            # a few iterations: checks that it runs
  python tools/bench.py model --json bench.json  # also write the numbers as JSON
  python tools/bench.py onnx-compare OLD.onnx NEW.onnx --json cmp.json  # two graphs, interleaved
  python tools/bench.py ops --json benchmarks/ops.json  # each CPU kernel against plain lax at DepthNet's shapes
  python tools/bench.py page                     # BENCHMARKS.md's headline table from benchmarks/*.json

Every section is a module in tools/benchlib/ with DESCRIPTION, add_arguments(parser) and
run(args) -> {"rows": [...], "columns": [(key, header), ...], "notes": [...], ...}; add it to
SECTIONS below. Numbers belong in BENCHMARKS.md only with the command that produced them.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import pathlib
import shlex
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent
# benchlib; borejax from a checkout without installing; the PyTorch reference (tests/reference)
for path in (HERE, HERE.parent):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from benchlib import common  # noqa: E402

# section name → module under tools/benchlib/
SECTIONS = {
    "model": "benchlib.model",
    "losses": "benchlib.losses",
    "data": "benchlib.data",
    "onnx": "benchlib.onnx",
    "onnx-compare": "benchlib.onnx_compare",
    "train": "benchlib.train",
    "learn": "benchlib.learn",
    "hostmem": "benchlib.hostmem",
    "profile": "benchlib.profile",
    "pose": "benchlib.pose",
    "ops": "benchlib.ops",
    "torch": "benchlib.torch_step",
    "infer": "benchlib.infer",
    "run": "benchlib.run",
    "suite": "benchlib.suite",
    "page": "benchlib.page",
}


def _as_result(result) -> dict:
    """Sections may return just a list of row dicts; their keys become the columns."""
    if isinstance(result, dict):
        return result
    keys: list[str] = []
    for row in result:
        keys += [k for k in row if k not in keys]
    return {"rows": list(result), "columns": [(k, k) for k in keys]}


def _commit() -> str | None:
    """The checkout's commit, "+changes" when the work tree differs from it (None outside git)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=HERE,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+changes" if dirty else "")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    common_args = argparse.ArgumentParser(add_help=False)
    common_args.add_argument("--quick", action="store_true", help="few iterations, to check that the section runs")
    common_args.add_argument("--json", type=pathlib.Path, metavar="FILE", help="also write the results to FILE")
    sub = parser.add_subparsers(dest="section", required=True, metavar="SECTION")
    for name, module_name in SECTIONS.items():
        module = importlib.import_module(module_name)
        description = getattr(module, "DESCRIPTION", " ".join((module.__doc__ or name).split("\n\n")[0].split()))
        section = sub.add_parser(name, help=description, description=description, parents=[common_args])
        if hasattr(module, "add_arguments"):
            module.add_arguments(section)
    return parser


def main(argv: list[str] | None = None) -> int:
    from borejax import runtime

    # Before JAX starts: measure with the CPU defaults borejax's programs run with.
    runtime.program_defaults()
    args = build_parser().parse_args(argv)
    module = importlib.import_module(SECTIONS[args.section])
    result = _as_result(module.run(args))
    argv = sys.argv[1:] if argv is None else argv
    result = {"section": args.section, "quick": args.quick, "machine": common.machine(),
              "date": datetime.date.today().isoformat(), "commit": _commit(),
              "command": "python tools/bench.py " + shlex.join(argv), **result}
    print(f"## {args.section}\n")
    print(common.markdown_table(result["rows"], result["columns"]))
    for note in result.get("notes", []):
        print(f"\n- {note}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = dict(result, columns=[list(c) for c in result["columns"]])
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
