"""int8 copies of the exported graph (borejax.export.quantize, ``tools/export_onnx.py --int8``).

Fast: the calibration / check frame split, the TensorRT rules for Q/DQ graphs, and both presets
on a small hand-written graph (where the Q/DQ go, what stays float, what ONNX Runtime fuses).
Slow: a small DepthNet trained by the real trainer for 100 steps, exported through the CLI with
``--int8``: the file passes the op-list check and the accuracy gate, its report lies beside it; and
a gate set too strict refuses to write anything.
"""

from __future__ import annotations

import json
import pathlib

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from borejax.export import onnx as bx_onnx
from borejax.export import quantize
from tests.marks import slow

SIZE = (64, 96)


# ---------------------------------------------------------------------------------------------
# frames


def test_split_is_disjoint_and_spread_over_the_sequence():
    calib, check = quantize._split_indices(100, 32, 16)
    assert len(calib) == 32 and len(check) == 16 and not set(calib) & set(check)
    assert min(check) < 20 and max(check) > 80  # check frames from the whole sequence, not its end
    calib, check = quantize._split_indices(5, 32, 16)  # fewer frames than asked: all used, still disjoint
    assert sorted(calib + check) == list(range(5)) and check
    with pytest.raises(ValueError, match="at least 2 frames"):
        quantize._split_indices(1, 4, 2)


def test_frames_from_an_image_folder_are_prepared_as_inference_does(tmp_path):
    from borejax.infer import network_input

    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (48, 80, 3), dtype=np.uint8) for _ in range(9)]
    for k, img in enumerate(images):
        cv2.imwrite(str(tmp_path / f"{k:03d}.png"), img[..., ::-1])  # files are BGR, frames RGB
    fr = quantize.frames_for_quantization(tmp_path, *SIZE, calibration_frames=6, check_frames=3, crop=True)
    assert fr.calibration.shape == (6, 3, *SIZE) and fr.check.shape == (3, 3, *SIZE)
    assert fr.calibration.dtype == np.float32 and fr.check_gt is None
    # each check frame is one of the files, prepared exactly as borejax.infer prepares it ...
    k = int(pathlib.Path(fr.check_names[0]).stem)
    np.testing.assert_array_equal(fr.check[0], network_input(images[k], *SIZE, crop=True).transpose(2, 0, 1))
    # ... and none of them is a calibration frame
    for c in fr.check:
        assert not any(np.array_equal(c, x) for x in fr.calibration)


def test_frames_from_a_video_are_spread_over_it_and_disjoint(tmp_path):
    from borejax.infer import iter_frames, network_input

    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (80, 48))
    assert writer.isOpened()
    for k in range(12):  # each frame a different flat grey, so frames can be told apart after decoding
        writer.write(np.full((48, 80, 3), 20 * k, np.uint8))
    writer.release()
    fr = quantize.frames_for_quantization(video, *SIZE, calibration_frames=4, check_frames=2)
    assert fr.calibration.shape == (4, 3, *SIZE) and fr.check.shape == (2, 3, *SIZE) and fr.check_gt is None
    decoded = [network_input(img, *SIZE).transpose(2, 0, 1) for _, img in iter_frames(video)]

    def which(x):
        return int(np.argmin([np.abs(x - d).mean() for d in decoded]))

    calib, check = [which(x) for x in fr.calibration], [which(x) for x in fr.check]
    assert not set(calib) & set(check) and len(set(calib + check)) == 6
    assert min(calib + check) <= 1 and max(calib + check) >= 10  # the whole clip, not its start
    for x, k in zip(fr.check, check):
        np.testing.assert_array_equal(x, decoded[k])  # prepared as inference prepares a frame


def test_frames_from_a_dataset_root_check_on_validation_scenes_with_gt(smoke_root):
    fr = quantize.frames_for_quantization(smoke_root, *SIZE, calibration_frames=5, check_frames=3)
    assert len(fr.calibration) == 5 and len(fr.check) == 3
    assert all(n.startswith(tuple((smoke_root / "training" / "val.txt").read_text().split())) for n in fr.check_names)
    assert len(fr.check_gt) == 3 and all(g.shape == SIZE and (g > 0).mean() > 0.5 for g in fr.check_gt)


def test_frames_errors_name_the_flag(tmp_path):
    with pytest.raises(ValueError, match="--calibration .*no such file"):
        quantize.frames_for_quantization(tmp_path / "missing", *SIZE)
    cv2.imwrite(str(tmp_path / "one.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="--calibration"):
        quantize.frames_for_quantization(tmp_path / "one.png", *SIZE)
    with pytest.raises(ValueError, match="--calibration-frames 0"):
        quantize.frames_for_quantization(tmp_path, *SIZE, calibration_frames=0)


def test_depth_agreement():
    ref = np.full((1, 1, 2, 2), 2.0)
    got = ref * np.array([1.0, 1.0, 1.1, 1.5]).reshape(1, 1, 2, 2)
    a = quantize.depth_agreement(got, ref)
    assert a["abs_rel"] == pytest.approx(0.15) and a["delta1"] == 0.75 and a["max_rel"] == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------------
# TensorRT rules for Q/DQ graphs


def _qdq_conv_graph(zero_point: np.ndarray, weight_behind_dq: bool = True, scale_input: bool = False):
    w = np.random.default_rng(0).integers(-127, 128, (4, 3, 3, 3)).astype(np.int8)
    inits = [numpy_helper.from_array(np.float32(0.02), "s"), numpy_helper.from_array(zero_point, "zp"),
             numpy_helper.from_array(np.full(4, 0.01, np.float32), "ws"),
             numpy_helper.from_array(np.zeros(4, np.int8), "wzp")]
    nodes = [helper.make_node("QuantizeLinear", ["image", "sx" if scale_input else "s", "zp"], ["xq"]),
             helper.make_node("DequantizeLinear", ["xq", "s", "zp"], ["xd"])]
    if weight_behind_dq:
        inits.append(numpy_helper.from_array(w, "wq"))
        nodes.append(helper.make_node("DequantizeLinear", ["wq", "ws", "wzp"], ["w"], axis=0))
    nodes.append(helper.make_node("Conv", ["xd", "w" if weight_behind_dq else "wx"], ["depth"], pads=[1, 1, 1, 1]))
    inputs = [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 8, 8])]
    if not weight_behind_dq:
        inputs.append(helper.make_tensor_value_info("wx", TensorProto.FLOAT, [4, 3, 3, 3]))
    if scale_input:
        inputs.append(helper.make_tensor_value_info("sx", TensorProto.FLOAT, []))
    g = helper.make_graph(nodes, "g", inputs, [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 4, 8, 8])],
                          inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_tensorrt_check_takes_explicit_quantization_and_flags_what_trt_rejects():
    assert bx_onnx.check_tensorrt_compat(_qdq_conv_graph(np.int8(0))) == []  # Conv weight = DQ(int8 constant)
    u8 = bx_onnx.check_tensorrt_compat(_qdq_conv_graph(np.uint8(128)))
    assert len(u8) == 2 and all("zero point 0" in p for p in u8), u8
    assert bx_onnx.check_tensorrt_compat(_qdq_conv_graph(np.uint8(128)), symmetric_int8=False) == []
    assert any("zero point 0" in p for p in bx_onnx.check_tensorrt_compat(_qdq_conv_graph(np.int8(3))))
    assert any("not constant" in p for p in bx_onnx.check_tensorrt_compat(_qdq_conv_graph(np.int8(0), scale_input=True)))
    assert any("not an initializer" in p
               for p in bx_onnx.check_tensorrt_compat(_qdq_conv_graph(np.int8(0), weight_behind_dq=False)))


# ---------------------------------------------------------------------------------------------
# the presets on a small graph: conv, residual add, a weight MatMul, upsampling, a head


def _small_float_graph() -> onnx.ModelProto:
    rng = np.random.default_rng(1)

    def init(name, *shape, s=0.3):
        return numpy_helper.from_array((s * rng.standard_normal(shape)).astype(np.float32), name)

    h, w = 16, 24
    nodes = [
        helper.make_node("Conv", ["image", "w1", "b1"], ["c1"], pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["c1"], ["r1"]),
        helper.make_node("Conv", ["r1", "w2", "b2"], ["c2"], pads=[1, 1, 1, 1]),
        helper.make_node("Add", ["r1", "c2"], ["a2"]),  # residual: r1 feeds a Conv and an Add
        helper.make_node("MatMul", ["a2", "wm"], ["m"]),  # a weight MatMul over the last axis
        helper.make_node("Resize", ["m", "", "scales"], ["up"], mode="linear"),
        helper.make_node("Conv", ["up", "w3", "b3"], ["c3"], pads=[1, 1, 1, 1]),  # the float tail
        helper.make_node("Sigmoid", ["c3"], ["sg"]),
        helper.make_node("Add", ["sg", "eps"], ["depth"]),
    ]
    inits = [init("w1", 8, 3, 3, 3), init("b1", 8, s=0.1), init("w2", 8, 8, 3, 3, s=0.15), init("b2", 8, s=0.1),
             init("wm", w, w, s=0.2), numpy_helper.from_array(np.array([1, 1, 2, 2], np.float32), "scales"),
             init("w3", 1, 8, 3, 3), init("b3", 1), numpy_helper.from_array(np.float32(0.1), "eps")]
    for k, n in enumerate(nodes):
        n.name = "head" if n.output[0] == "c3" else f"{n.op_type.lower()}_{k}"
    g = helper.make_graph(nodes, "small", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])],
                          [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, 2 * h, 2 * w])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(m, full_check=True)
    return m


def _frames(n_calib=12, n_check=4) -> quantize.QuantFrames:
    rng = np.random.default_rng(2)
    base = rng.uniform(0, 1, (1, 3, 16, 24)).astype(np.float32)
    x = np.clip(base + 0.2 * rng.standard_normal((n_calib + n_check, 3, 16, 24)), 0, 1).astype(np.float32)
    return quantize.QuantFrames("random", x[:n_calib], x[n_calib:], [str(k) for k in range(n_check)])


def _consumers(model):
    out: dict[str, list] = {}
    for n in model.graph.node:
        for i in n.input:
            out.setdefault(i, []).append(n)
    return out


def test_tensorrt_preset_puts_symmetric_qdq_on_conv_and_matmul_inputs_only():
    fp32, frames = _small_float_graph(), _frames()
    q = quantize.quantize_int8(fp32, frames.calibration, "tensorrt", progress=False)
    onnx.checker.check_model(q, full_check=True)
    assert bx_onnx.check_tensorrt_compat(q) == []  # int8, zero point 0, constant scales
    inits = {t.name: numpy_helper.to_array(t) for t in q.graph.initializer}
    consumers = _consumers(q)
    dqs = [n for n in q.graph.node if n.op_type == "DequantizeLinear"]
    assert dqs and all(c.op_type in ("Conv", "MatMul") for d in dqs for c in consumers[d.output[0]])
    producer = {o: n for n in q.graph.node for o in n.output}
    convs = [n for n in q.graph.node if n.op_type == "Conv"]
    # weights per output channel, as float + Q + DQ (the form TensorRT folds); biases stay float
    for conv in convs[:2]:
        wdq = producer[conv.input[1]]
        assert wdq.op_type == "DequantizeLinear" and inits[wdq.input[1]].shape == (8,)
        assert producer[wdq.input[0]].op_type == "QuantizeLinear"
        assert conv.input[2] in inits and inits[conv.input[2]].dtype == np.float32
    # the residual Add reads the float tensor, not the DequantizeLinear that feeds the Conv
    add = next(n for n in q.graph.node if n.op_type == "Add" and "eps" not in n.input)
    assert all(producer.get(i) is None or producer[i].op_type != "DequantizeLinear" for i in add.input)
    # the head after the last Resize stays float
    assert quantize.float_tail_nodes(fp32) == ["head"]
    tail = convs[-1]
    assert tail.name == "head" and producer[tail.input[0]].op_type == "Resize" and tail.input[1] in inits
    acc = quantize.accuracy(q, fp32, frames, level="basic")
    assert acc["finite"] and 0 < acc["vs_fp32"]["abs_rel"] < 0.02, acc


def test_cpu_preset_fuses_into_onnxruntime_int8_kernels(tmp_path):
    import onnxruntime as ort

    fp32, frames = _small_float_graph(), _frames()
    q = quantize.quantize_int8(fp32, frames.calibration, "cpu", progress=False)
    onnx.checker.check_model(q, full_check=True)
    assert bx_onnx.check_tensorrt_compat(q, symmetric_int8=False) == []  # TensorRT-parseable ops otherwise
    assert any("zero point 0" in p for p in bx_onnx.check_tensorrt_compat(q))  # uint8 activations
    inits = {t.name: t for t in q.graph.initializer}
    zps = [inits[n.input[2]] for n in q.graph.node if n.op_type == "QuantizeLinear"]
    assert zps and all(z.data_type == TensorProto.UINT8 for z in zps)
    # What ONNX Runtime makes of it: the two quantized Convs become QLinearConv, the MatMul
    # MatMulIntegerToFloat, and the float tail stays a float Conv.
    so = ort.SessionOptions()
    so.optimized_model_filepath = str(tmp_path / "opt.onnx")
    ort.InferenceSession(q.SerializeToString(), so, providers=["CPUExecutionProvider"])
    ops = [n.op_type for n in onnx.load(str(tmp_path / "opt.onnx")).graph.node]
    assert ops.count("QLinearConv") == 2 and ops.count("MatMulIntegerToFloat") == 1, ops
    assert "Conv" in ops or "FusedConv" in ops, ops
    acc = quantize.accuracy(q, fp32, frames, level="all")
    assert acc["finite"] and 0 < acc["vs_fp32"]["abs_rel"] < 0.02, acc
    with pytest.raises(ValueError, match="--int8 gpu"):
        quantize.quantize_int8(fp32, frames.calibration, "gpu")
    with pytest.raises(ValueError, match="--calibration-method mean"):
        quantize.quantize_int8(fp32, frames.calibration, "cpu", method="mean")


# ---------------------------------------------------------------------------------------------
# a small trained DepthNet through the CLI


REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def trained_checkpoint(tmp_path_factory, smoke_root):
    """A DepthNet trained by the real trainer (configs/smoke.py, stage 1 alone, 100 steps; the
    smoke run's stage-1 program, so the suite compiles it once). A supervised fit to these few
    frames' GT depth is no stand-in: it memorises them, and the memorised network amplifies int8
    noise (AbsRel 0.03-0.07 against float32, where self-supervised weights stay far below the gate)."""
    from borejax import train

    base = tmp_path_factory.mktemp("quant_train")
    rc = train.main(["--config", str(REPO / "configs" / "smoke.py"), "--workdir", str(base / "run"),
                     "--config.stage=stage1", "--config.stage1.epochs=1", "--config.stage1.steps_per_epoch=100",
                     "--config.log_every=50", "--config.checkpoint_every=1000"])
    assert rc == 0
    records = [json.loads(line) for line in (base / "run" / "metrics.jsonl").read_text().splitlines()]
    constant = next(r["abs_rel"] for r in records if r["kind"] == "val_constant")
    best = min(r["abs_rel"] for r in records if r["kind"] == "val")
    assert best < 0.98 * constant, (best, constant)  # it learned more of the rooms than their scale
    return base / "run"


def _export(ckpt, out, *extra):
    from borejax.tools import export_onnx

    return export_onnx.main(["--checkpoint", str(ckpt), "--height", str(SIZE[0]), "--width", str(SIZE[1]),
                             "--output", str(out), *extra])


@slow()
def test_int8_export_of_a_trained_model_passes_the_op_list_and_the_gate(trained_checkpoint, smoke_root, tmp_path):
    out = tmp_path / "depthnet.onnx"
    assert _export(trained_checkpoint, out, "--int8", "cpu", "--calibration", str(smoke_root),
                   "--calibration-frames", "8", "--check-frames", "4") == 0
    q_path = tmp_path / "depthnet_int8_cpu.onnx"
    q = onnx.load(str(q_path))
    onnx.checker.check_model(q, full_check=True)
    assert bx_onnx.check_tensorrt_compat(q, symmetric_int8=False) == []
    # the float32 interface is kept
    for vi, name in ((q.graph.input[0], bx_onnx.INPUT_NAME), (q.graph.output[0], bx_onnx.OUTPUT_NAME)):
        assert vi.name == name and vi.type.tensor_type.elem_type == TensorProto.FLOAT
    ops = {n.op_type for n in q.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    report = json.loads((tmp_path / "depthnet_int8_cpu.json").read_text())
    assert report["file"] == q_path.name and report["preset"] == "cpu" and report["frames"] == 4
    assert report["calibration_frames"] == 8 and report["max_abs_rel"] == 0.01
    assert 0 < report["vs_fp32"]["abs_rel"] <= 0.01 and report["vs_fp32"]["delta1"] > 0.99
    assert set(report["vs_gt"]) == {"fp32", "copy"} and "abs_rel" in report["vs_gt"]["copy"]
    # the report's figures are what the written file gives
    frames = quantize.frames_for_quantization(smoke_root, *SIZE, calibration_frames=8, check_frames=4)
    fp32 = onnx.load(str(out))
    again = quantize.accuracy(q, fp32, frames, level="all")
    assert again["vs_fp32"]["abs_rel"] == pytest.approx(report["vs_fp32"]["abs_rel"], rel=1e-6)
    # The TensorRT preset of the same graph: strict TensorRT rules, and within the gate too.
    t = quantize.quantize_int8(fp32, frames.calibration, "tensorrt", progress=False)
    assert bx_onnx.check_tensorrt_compat(t) == []
    consumers = _consumers(t)
    assert all(c.op_type in ("Conv", "MatMul") for n in t.graph.node if n.op_type == "DequantizeLinear"
               for c in consumers[n.output[0]])
    assert quantize.accuracy(t, fp32, frames, level="basic")["vs_fp32"]["abs_rel"] <= 0.01


@slow()
def test_too_strict_int8_gate_refuses_to_write_and_says_why(trained_checkpoint, smoke_root, tmp_path, capsys):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    rc = _export(trained_checkpoint, out_dir / "depthnet.onnx", "--int8", "tensorrt", "--calibration", str(smoke_root),
                 "--calibration-frames", "4", "--check-frames", "2", "--int8-max-abs-rel", "1e-7")
    err = capsys.readouterr().err
    assert rc == 2
    assert "AbsRel" in err and "--int8-max-abs-rel 1e-07" in err and "nothing was written" in err, err
    assert list(out_dir.iterdir()) == []  # not the float32 file either, nor a temporary one
