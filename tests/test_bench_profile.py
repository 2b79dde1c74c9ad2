"""tools/benchlib/profile.py: charging XLA:CPU's thread-pool task time to the ops in flight,
FLOPs read from compiled HLO, and the grouping of op names by network part."""

import pathlib
import sys

import jax
import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tools"))
from benchlib import profile  # noqa: E402

W1, W2, PY = (1, 11), (1, 12), (1, 13)
NAMES = {W1: "tf_XLAEigen/1", W2: "tf_XLAEigen/2", PY: "python"}


def _x(tid, name, ts, dur=0.0):
    return {"ph": "X", "pid": tid[0], "tid": tid[1], "name": name, "ts": float(ts), "dur": float(dur)}


def _region(tid, a, b):
    return [_x(tid, "ThreadpoolListener::StartRegion", a), _x(tid, "ThreadpoolListener::StopRegion", b)]


def test_task_regions_are_charged_to_the_ops_in_flight():
    events = [
        _x(PY, "PjitFunction(step)", 0, 100),  # not a worker thread: ignored
        _x(W1, "ThunkExecutor::Execute", 0, 90),  # a wrapper around the ops: not counted
        _x(W1, "fusion.1", 0, 10),  # an op that ran on its own thread
        _x(W1, "dot.1", 10, 1), _x(W1, "end: dot.1", 40, 2),  # async: in flight over [10, 42]
        *_region(W1, 11, 31),  # midpoint 21: only dot.1 in flight -> 20
        _x(W2, "convolution.2", 25, 1), _x(W2, "end: convolution.2", 60, 1),  # in flight over [25, 61]
        *_region(W2, 12, 18),  # midpoint 15: dot.1 -> 6
        *_region(W2, 30, 34),  # midpoint 32: both in flight -> 2 each
        *_region(W2, 50, 60),  # midpoint 55: convolution.2 -> 10
        *_region(W1, 70, 80), _x(W1, "fusion.3", 72, 3),  # a nested op keeps its 3; 7 left, nothing in flight
        *_region(W1, 84, 90), _x(W1, "dot.5", 84, 4), _x(W1, "end: dot.5", 89),  # 4 its own, 2 of the task
    ]
    per_op, unattributed, span = profile.thread_time(events, NAMES)
    # the split ops also keep their launch events (1 each): the calling thread's part of the work
    assert dict(per_op) == pytest.approx({"fusion.1": 10, "dot.1": 29, "convolution.2": 13, "fusion.3": 3,
                                          "dot.5": 6})
    assert unattributed == pytest.approx(7)
    assert span == pytest.approx(90 + (61 - 12))


def test_thread_time_needs_worker_threads():
    with pytest.raises(RuntimeError, match="worker threads"):
        profile.thread_time([_x(PY, "dot.1", 0, 5)], NAMES)


def test_hlo_flops_of_a_dot_and_a_convolution():
    def f(x, w, img, k):
        y = jax.lax.conv_general_dilated(img, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return x @ w, y

    args = (np.ones((24, 40), np.float32), np.ones((40, 8), np.float32),
            np.ones((2, 9, 7, 5), np.float32), np.ones((3, 3, 5, 6), np.float32))
    ops = profile.hlo_ops(jax.jit(f).lower(*args).compile().as_text())
    flops = sorted(o["flops"] for o in ops.values() if o["kind"] in ("dot", "convolution"))
    # the dot: 2·24·8·40; the convolution: 2 · (2·9·7·6 outputs) · (3·3·5 taps per output)
    assert flops == [2 * 24 * 8 * 40, 2 * (2 * 9 * 7 * 6) * (3 * 3 * 5)]


@pytest.mark.parametrize("op_name, group", [
    ("jit(step)/transpose(jvp(DepthNet))/DepthNet.decode/decoder/upconvs3_3/conv/conv/conv_general_dilated",
     "DepthNet backward decoder/upconvs3_3"),
    ("jit(step)/jvp(PoseNet)/encoder/encoder/layer1_0/conv1/conv_general_dilated", "PoseNet forward encoder/layer1_0"),
    ("jit(step)/SegNet.encode/encoder/mhca_stages_1/x/dot_general", "SegNet forward encoder/mhca_stages_1"),
    ("jit(step)/mul", "losses+Adam forward"),
    ("", "no op_name (copies and fusions XLA made)"),
])
def test_op_names_group_by_network_part(op_name, group):
    assert profile.group_of(op_name) == group
