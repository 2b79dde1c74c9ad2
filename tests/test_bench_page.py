"""tools/bench.py page: BENCHMARKS.md's headline table is rebuilt from the sections' JSON."""

import json
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tools"))

from benchlib import page, run  # noqa: E402

MACHINE = {"cpu_model": "Test CPU (avx2)", "cpu_count": 2}


def _write(folder: pathlib.Path, name: str, **payload) -> None:
    payload = {"quick": False, "machine": MACHINE, "date": "2026-12-22", "commit": "abc1234", **payload}
    (folder / name).write_text(json.dumps(payload))


def _args(results, page_path, check=False):
    import argparse

    return argparse.Namespace(results=results, page=page_path, check=check, quick=False)


def test_table_is_rebuilt_between_the_markers_and_check_sees_a_stale_one(tmp_path):
    results = tmp_path / "benchmarks"
    results.mkdir()
    # one section's results in two files (each tier run on its own): both appear
    _write(results, "suite_all.json", section="suite", command="python tools/bench.py suite --tiers all",
           rows=[{"tier": "all", "seconds": 540.0, "result": "12 passed"}])
    _write(results, "suite_fast.json", section="suite", command="python tools/bench.py suite",
           rows=[{"tier": "fast", "seconds": 150.0, "result": "10 passed"}])
    _write(results, "torch.json", section="torch", command="python tools/bench.py torch",
           rows=[{"size": "256x320", "batch": 4, "impl": "borejax (jit)", "median_s": 2.0, "compile_s": 30.0,
                  "peak_rss_mb": 4096.0},
                 {"size": "256x320", "batch": 4, "impl": "PyTorch 2.13.0 (eager, glibc)", "median_s": 5.0,
                  "peak_rss_mb": 2048.0}])
    _write(results, "quick.json", section="suite", quick=True, command="x", rows=[{"tier": "fast", "seconds": 1.0,
                                                                                   "result": "1 passed"}])
    md = tmp_path / "BENCHMARKS.md"
    md.write_text(f"# page\n\n{page.START}\nold table\n{page.END}\n\n## Tried and rejected\n- x\n")

    with pytest.raises(SystemExit):
        page.run(_args(results, md, check=True))
    page.run(_args(results, md))
    text = md.read_text()
    assert "old table" not in text and text.endswith("## Tried and rejected\n- x\n")
    table = text.split(page.START)[1].split(page.END)[0]
    # torch rows come before the suite's (ORDER), the quick run is ignored, each row names command/date/host
    assert table.index("train step") < table.index("everything") < table.index("fast tier")
    assert "2.00 s vs PyTorch 5.00 s (2.50x)" in table and "30 s" in table and "4.0 GiB (PyTorch 2.0 GiB)" in table
    assert "2.5 min (10 passed)" in table and "9.0 min (12 passed)" in table and "1 passed" not in table
    # each row cites its file's source, listed once under the table with command, date, commit, host
    sources = [line for line in table.splitlines() if line.startswith("[")]
    assert len(sources) == 3 and all("Test CPU (avx2), 2 cores" in s and "2026-12-22 (abc1234)" in s for s in sources)
    assert "`python tools/bench.py suite`" in sources[2] and "| [3] |" in table.split("fast tier")[1].split("\n")[0]
    page.run(_args(results, md, check=True))  # now up to date: no SystemExit


def test_page_without_markers_or_results_names_what_is_missing(tmp_path):
    md = tmp_path / "BENCHMARKS.md"
    md.write_text("# no markers\n")
    with pytest.raises(SystemExit, match="no section JSON"):
        page.run(_args(tmp_path, md))
    _write(tmp_path, "suite.json", section="suite", command="c", rows=[{"tier": "fast", "seconds": 1.0, "result": "ok"}])
    with pytest.raises(SystemExit, match="marker"):
        page.run(_args(tmp_path, md))


def test_run_rows_come_from_each_stages_done_json(tmp_path):
    (tmp_path / "stage1").mkdir()
    (tmp_path / "stage1" / "done.json").write_text(json.dumps({
        "steps": 10, "seconds_this_run": 12.34, "best_metric": 0.2, "best_metric_name": "abs_rel",
        "untrained_val": {"abs_rel": 0.3}, "constant_val": {"abs_rel": 0.25}}))
    (tmp_path / "stage2").mkdir()
    (tmp_path / "stage2" / "done.json").write_text(json.dumps({
        "steps": 5, "seconds_this_run": 3.0, "best_metric": 0.1, "best_metric_name": "photo"}))
    rows = run.stage_rows(tmp_path)
    assert rows == [{"stage": "stage1", "steps": 10, "seconds": 12.3, "abs_rel": 0.2, "untrained_abs_rel": 0.3,
                     "constant_abs_rel": 0.25},
                    {"stage": "stage2", "steps": 5, "seconds": 3.0, "abs_rel": None, "untrained_abs_rel": None,
                     "constant_abs_rel": None}]


def test_ops_rows_weigh_each_shape_by_its_calls(tmp_path):
    def row(case, op, calls, pass_, cpu_ms, plain_ms):
        return {"case": case, "op": op, "shape": "s", "calls": calls, "pass": pass_, "cpu_ms": cpu_ms,
                "plain_ms": plain_ms, "speedup": plain_ms / cpu_ms}

    rows = [row("train 12x256x320", "depthwise", 3, "forward", 1.0, 2.0),
            row("train 12x256x320", "depthwise", 1, "forward", 2.0, 2.0),  # (6 + 2) / (3 + 2) = 1.6x
            row("train 12x256x320", "depthwise", 1, "forward+backward", 4.0, 12.0),
            row("infer 1x256x320", "depthwise", 1, "forward", 1.0, 0.5),
            row("train 12x256x320", "batch_norm", 2, "forward+backward", 1.0, 1.25)]
    _write(tmp_path, "ops.json", section="ops", command="python tools/bench.py ops", jaxlib="0.10.2", rows=rows)
    figures = page.headline(tmp_path)[0]
    assert [(r["figure"], r["value"]) for r in figures] == [
        ("`ops.depthwise`: plain lax time / CPU kernel time (jaxlib 0.10.2, DepthNet's shapes)",
         "train 12x256x320: fwd+bwd 3.00x, fwd 1.60x; infer 1x256x320: fwd 0.50x"),
        ("`ops.batch_norm`: plain lax time / CPU kernel time (jaxlib 0.10.2, DepthNet's shapes)",
         "train 12x256x320: fwd+bwd 1.25x")]
