"""tools/bench.py ops: each fast CPU kernel against its plain reference at DepthNet's shapes; the
quick mode on the smallest encoder and input, for the JSON the page and a reader rely on."""

import dataclasses
import json
import pathlib
import sys

import jaxlib

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tools"))
import bench  # noqa: E402
from benchlib import common  # noqa: E402

from borejax import ops  # noqa: E402


def test_quick_run_writes_every_kernel_at_the_models_shapes(tmp_path):
    out = tmp_path / "ops.json"
    assert bench.main(["ops", "--quick", "--encoder", "mpvit_micro", "--size", "32x32", "--batch", "1",
                       "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["section"] == "ops" and d["quick"] is True and d["command"].startswith("python tools/bench.py ops --quick")
    assert {"date", "commit", "machine"} <= set(d) and d["machine"]["cpu_model"]
    assert d["jaxlib"] == jaxlib.__version__ and d["isa"] == common.isa()
    assert [c[0] for c in d["columns"]] == ["case", "op", "shape", "calls", "pass", "cpu_ms", "plain_ms", "speedup"]
    fields = {f.name for f in dataclasses.fields(ops.Ops)} - {"name"}
    # DepthNet calls every op but the stem's max pool (PoseNet's); inference has no training-mode BatchNorm
    called = {"train 3x32x32": fields - {"max_pool"}, "infer 1x32x32": fields - {"max_pool", "batch_norm"}}
    assert {case: {op for op, n in per_op.items() if n["calls"]} for case, per_op in d["model_calls"].items()} == called
    for case, names in called.items():
        rows = [r for r in d["rows"] if r["case"] == case]
        passes = ["forward", "forward+backward"] if case.startswith("train") else ["forward"]
        # the ops where the CPU set runs a kernel of its own (its conv is lax's but on tiny maps)
        own = {op for op, n in d["model_calls"][case].items() if n["kernel_calls"]}
        assert names - {"conv"} <= own <= names
        # --quick: each op's commonest shape, once per pass
        assert sorted((r["op"], r["pass"]) for r in rows) == sorted((op, p) for op in own for p in passes)
        for r in rows:
            assert 1 <= r["calls"] <= d["model_calls"][case][r["op"]]["kernel_calls"] and r["shape"]
            assert r["cpu_ms"] > 0 and r["plain_ms"] > 0 and r["speedup"] == r["plain_ms"] / r["cpu_ms"]
