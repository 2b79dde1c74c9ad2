"""Section `page`: BENCHMARKS.md's headline table, rebuilt from the JSON files that the other
sections wrote with `--json` (by default every benchmarks/*.json).

  python tools/bench.py page                       # rewrite the table in BENCHMARKS.md
  python tools/bench.py page --check               # exit 1 if the page's table is not the JSON's

Each headline row names the figure, its value and its source: the command that made it, the date,
the commit and the host, listed under the table.
Only the part of BENCHMARKS.md between the two marker lines is rewritten.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
START = "<!-- headline table: made by `python tools/bench.py page` from benchmarks/*.json; do not edit -->"
END = "<!-- end of headline table -->"
DESCRIPTION = "rebuild BENCHMARKS.md's headline table from benchmarks/*.json"
COLUMNS = [("figure", "figure"), ("value", "value"), ("source", "source")]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--results", type=pathlib.Path, default=ROOT / "benchmarks",
                        help="folder of section JSON files (default: benchmarks/)")
    parser.add_argument("--page", type=pathlib.Path, default=ROOT / "BENCHMARKS.md", help="page to update")
    parser.add_argument("--check", action="store_true", help="only compare; exit status 1 when they differ")


def _num(v, digits: int = 3) -> str:
    if v is None:
        return "–"
    return f"{v:.{digits}g}" if isinstance(v, float) and abs(v) < 100 else f"{v:.0f}" if isinstance(v, float) else str(v)


def _rows_torch(d: dict) -> list[tuple[str, str]]:
    """Stage-2 train step against PyTorch (section `torch`): medians over its rounds."""
    import statistics

    out = []
    for size in dict.fromkeys(r["size"] for r in d["rows"]):
        ours = [r for r in d["rows"] if r["size"] == size and r.get("impl", "").startswith("borejax")]
        theirs = [r for r in d["rows"] if r["size"] == size and r.get("impl", "").startswith("PyTorch")
                  and "glibc" in r.get("impl", "")] or \
                 [r for r in d["rows"] if r["size"] == size and r.get("impl", "").startswith("PyTorch")]
        if not ours or not isinstance(ours[0].get("median_s"), (int, float)):
            continue
        b = statistics.median(r["median_s"] for r in ours)
        text = f"{b:.2f} s"
        if theirs:
            t = statistics.median(r["median_s"] for r in theirs)
            text += f" vs PyTorch {t:.2f} s ({t / b:.2f}x)"
        batch = ours[0].get("batch")
        out.append((f"stage-2 train step, {size}, batch {batch} (borejax vs PyTorch eager)", text))
        compile_s = [r["compile_s"] for r in ours if r.get("compile_s") is not None]
        if compile_s:
            out.append((f"stage-2 step cold compile, {size}", f"{statistics.median(compile_s):.0f} s"))
        rss = [r["peak_rss_mb"] for r in ours if r.get("peak_rss_mb") is not None]
        if rss:
            torch_rss = [r["peak_rss_mb"] for r in theirs if r.get("peak_rss_mb") is not None]
            text = f"{max(rss) / 1024:.1f} GiB"
            if torch_rss:
                text += f" (PyTorch {max(torch_rss) / 1024:.1f} GiB)"
            out.append((f"stage-2 step peak memory (RSS), {size}", text))
    return out


def _rows_run(d: dict) -> list[tuple[str, str]]:
    rows = {r["stage"]: r for r in d["rows"]}
    name = "default run" if d.get("config", "default") == "default" else f"run of {d['config']}"
    out = []
    if "all" in rows:
        out.append((f"{name}: wall time, all stages", f"{rows['all']['seconds'] / 60:.1f} min"))
    for stage in ("stage1", "stage2"):
        r = rows.get(stage)
        if r and r.get("abs_rel") is not None:
            refs = []
            if r.get("untrained_abs_rel") is not None:
                refs.append(f"untrained {_num(r['untrained_abs_rel'], 4)}")
            if r.get("constant_abs_rel") is not None:
                refs.append(f"constant {_num(r['constant_abs_rel'], 4)}")
            out.append((f"{name}: best validation AbsRel, {stage}",
                        _num(r["abs_rel"], 4) + (f" ({', '.join(refs)})" if refs else "")))
    return out


def _rows_suite(d: dict) -> list[tuple[str, str]]:
    names = {"fast": 'test suite, fast tier (`-m "not slow"`, 2 workers)', "all": "test suite, everything (CI, 2 workers)"}
    return [(names.get(r["tier"], r["tier"]) + (f", {r['cache']} compilation cache" if r.get("cache") else ""),
             f"{r['seconds'] / 60:.1f} min ({r['result']})") for r in d["rows"]]


def _rows_infer(d: dict) -> list[tuple[str, str]]:
    """Inference latency (section `infer`): ms per batch by size and engine."""
    out = []
    for r in d["rows"]:
        text = f"{r['median_ms']:.1f} ms"
        if r.get("vs") is not None:
            text += f" ({r['vs']})"
        out.append((f"inference {r['size']} batch {r['batch']}: {r['engine']}", text))
    return out


def _rows_ops(d: dict) -> list[tuple[str, str]]:
    """Fast CPU kernels against plain lax (section `ops`): per op, plain / CPU time over the
    timed shapes, each weighted by how often DepthNet calls it; below 1x the kernel can go."""
    out = []
    for op in dict.fromkeys(r["op"] for r in d["rows"]):
        cases = []
        for case in dict.fromkeys(r["case"] for r in d["rows"]):
            ratios = []
            for pass_, short in (("forward+backward", "fwd+bwd"), ("forward", "fwd")):
                rows = [r for r in d["rows"] if (r["op"], r["case"], r["pass"]) == (op, case, pass_)]
                if rows:
                    ratio = sum(r["calls"] * r["plain_ms"] for r in rows) / sum(r["calls"] * r["cpu_ms"] for r in rows)
                    ratios.append(f"{short} {ratio:.2f}x")
            if ratios:
                cases.append(f"{case}: {', '.join(ratios)}")
        out.append((f"`ops.{op}`: plain lax time / CPU kernel time (jaxlib {d.get('jaxlib', '?')}, DepthNet's shapes)",
                    "; ".join(cases)))
    return out


EXTRACTORS = {"infer": _rows_infer, "torch": _rows_torch, "ops": _rows_ops, "run": _rows_run, "suite": _rows_suite}
ORDER = tuple(EXTRACTORS)


def headline(results: pathlib.Path) -> tuple[list[dict], list[str]]:
    """The table's rows from every non-quick section JSON under `results`, by section (ORDER),
    then file name, and the sources they cite: "command — date (commit), host", one per file."""
    found = []
    for path in sorted(results.glob("*.json")):
        d = json.loads(path.read_text())
        if d.get("section") in EXTRACTORS and not d.get("quick"):
            found.append((ORDER.index(d["section"]), path.name, d))
    rows, sources = [], []
    for _, name, d in sorted(found, key=lambda t: t[:2]):
        figures = EXTRACTORS[d["section"]](d)
        if not figures:
            continue
        machine = d.get("machine", {})
        sources.append(f"`{d.get('command', '?')}` — {d.get('date', '?')}"
                       + (f" ({d['commit']})" if d.get("commit") else "")
                       + f", {machine.get('cpu_model', '?')}, {machine.get('cpu_count', '?')} cores; benchmarks/{name}")
        rows += [{"figure": figure, "value": value, "source": f"[{len(sources)}]"} for figure, value in figures]
    return rows, sources


def render(rows: list[dict], sources: list[str]) -> str:
    lines = ["| " + " | ".join(h for _, h in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(str(r[k]) for k, _ in COLUMNS) + " |" for r in rows]
    lines += [""] + [f"[{i}] {src}  " for i, src in enumerate(sources, 1)]
    return "\n".join(lines).rstrip()


def run(args: argparse.Namespace) -> dict:
    rows, sources = headline(args.results)
    if not rows:
        raise SystemExit(f"bench page: no section JSON under {args.results} (run e.g. "
                         "`python tools/bench.py torch --json benchmarks/torch.json`)")
    text = args.page.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"bench page: {args.page} has no marker lines {START!r} ... {END!r}")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    new = head + START + "\n" + render(rows, sources) + "\n" + END + tail
    if args.check:
        if new != text:
            print(f"bench page: {args.page}'s table differs from {args.results}/*.json; run python tools/bench.py page",
                  file=sys.stderr)
            sys.exit(1)
    elif new != text:
        tmp = args.page.with_suffix(".md.tmp")
        tmp.write_text(new)
        tmp.replace(args.page)
    return {"rows": rows, "columns": COLUMNS, "notes": [f"{'checked' if args.check else 'wrote'} {args.page}"]}
