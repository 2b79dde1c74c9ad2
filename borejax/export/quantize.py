"""int8 copies of the exported DepthNet graph: static post-training quantization in QDQ format.

``onnxruntime.quantization.quantize_static`` does the work; this module decides what it is given:

- **frames**: :func:`frames_for_quantization` reads a folder of images, a video or an SC-Depth
  dataset root, prepares each frame exactly as ``borejax.infer`` does, and splits them into
  calibration frames and held-out check frames (never the same frame);
- **a preset** (:data:`PRESETS`): ``tensorrt`` (symmetric int8 activations, per-channel symmetric
  weights, Q/DQ only on the inputs of Conv and MatMul: TensorRT's explicit quantization) or ``cpu``
  (uint8 activations and 7-bit int8 weights, which ONNX Runtime's x86 and ARM kernels fuse into
  QLinearConv / MatMulIntegerToFloat);
- **what stays in float**: LayerNormalization, Softmax, GELU and every element-wise op are never
  quantized (only Conv and weight MatMuls are; :func:`activation_matmuls`, the attention's
  products, stay float), and :func:`float_tail_nodes` (the convolutions after the last
  upsampling) stay float: their error is not averaged away by later layers (docs/export.md has
  the measurements);
- **the gate**: :func:`accuracy` compares int8 depth with float32 depth on the check frames,
  and ``export_depthnet`` refuses to write a file whose AbsRel against float32 is over the limit.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any, Iterator, Sequence

import numpy as np
import onnx

__all__ = [
    "PRESETS",
    "CALIBRATION_METHODS",
    "QuantFrames",
    "Int8Preset",
    "frames_for_quantization",
    "quantize_int8",
    "float_tail_nodes",
    "activation_matmuls",
    "depth_agreement",
    "accuracy",
]

CALIBRATION_METHODS = ("minmax", "entropy", "percentile")


@dataclasses.dataclass(frozen=True)
class Int8Preset:
    """What ``quantize_static`` is told for one deployment target."""

    name: str
    activation_type: str  # "uint8" or "int8"
    activation_symmetric: bool
    # Ops whose outputs get no Q/DQ. ONNX Runtime fuses DQ→Conv→Q into QLinearConv, and
    # DQ→MatMul with a float output into MatMulIntegerToFloat (one kernel, where QLinearMatMul
    # needs a DQ after it); TensorRT wants Q/DQ on inputs only.
    float_output_ops: tuple[str, ...]
    # Weights as float + Q + DQ (the form TensorRT 8.6 folds) instead of int8 + DQ.
    weight_qdq_pair: bool
    # Biases as int32 + DQ (ONNX Runtime's fused kernels take them); TensorRT keeps float biases.
    quantize_bias: bool
    # 7-bit weights: x86 int8 kernels without VNNI (AVX2, AVX-512F) add u8 x s8 products in pairs
    # into int16 with saturation, which 8-bit weights overflow (docs/export.md has the error).
    reduce_range: bool
    # Accuracy is checked as the target computes: ORT's fused int8 kernels ("all"), or the Q/DQ
    # arithmetic done exactly ("basic": TensorRT accumulates int8 products in int32).
    check_level: str
    description: str
    # The attention's activation x activation MatMuls quantized too (both inputs calibrated).
    activation_matmuls: bool = False
    op_types: tuple[str, ...] = ("Conv", "MatMul")  # the op types that get Q/DQ


PRESETS: dict[str, Int8Preset] = {
    "cpu": Int8Preset(
        "cpu", "uint8", False, ("MatMul",), False, True, True, "all",
        "onnxruntime on x86 / ARM: uint8 activations (asymmetric), 7-bit int8 per-channel weights"),
    "tensorrt": Int8Preset(
        "tensorrt", "int8", True, ("Conv", "MatMul"), True, False, False, "basic",
        "TensorRT explicit quantization: int8 symmetric activations and per-channel weights, "
        "Q/DQ on Conv / MatMul inputs only, float biases"),
}


# ----------------------------------------------------------------------------------------------
# frames


@dataclasses.dataclass
class QuantFrames:
    """Network inputs (N, 3, H, W) float32 RGB in [0, 1], and GT depth of the check frames."""

    source: str
    calibration: np.ndarray
    check: np.ndarray
    check_names: list[str]
    check_gt: list[np.ndarray] | None = None  # (h, w) metres per check frame, 0 = invalid


def _evenly(n_total: int, n: int) -> list[int]:
    if n >= n_total:
        return list(range(n_total))
    return sorted({int(round(x)) for x in np.linspace(0, n_total - 1, n)})


def _split_indices(n_total: int, n_calib: int, n_check: int) -> tuple[list[int], list[int]]:
    """Disjoint calibration and check frame indices, both spread over the whole sequence."""
    if n_total < 2:
        raise ValueError(f"needs at least 2 frames (calibration and a held-out check frame), found {n_total}")
    want = min(n_total, n_calib + n_check)
    n_check = max(1, round(want * n_check / (n_calib + n_check)))
    picked = _evenly(n_total, want)
    step = len(picked) / n_check
    check = [picked[min(len(picked) - 1, int(k * step + step / 2))] for k in range(n_check)]
    calib = [i for i in picked if i not in set(check)]
    return calib, check


def _is_dataset_root(path: pathlib.Path) -> bool:
    return (path / "training" / "train.txt").is_file()


def frames_for_quantization(
    path: str | os.PathLike,
    height: int,
    width: int,
    *,
    calibration_frames: int = 32,
    check_frames: int = 16,
    crop: bool = False,
    depth_scale: float = 5000.0,
) -> QuantFrames:
    """Calibration and held-out check frames from ``path``, prepared as ``borejax.infer`` does.

    ``path``: a folder of images or a video (frames spread evenly over it, every few a check
    frame), a single image (it must then be both: an error), or an SC-Depth dataset root
    (``training/train.txt``: calibration from the training scenes, check frames from the
    validation scenes, with their GT depth, png / ``depth_scale`` or npy metres).
    """
    from borejax.data import DataError
    from borejax.data import io as dio
    from borejax.infer import count_frames, iter_frames
    from borejax.predict import UserError
    from borejax_deploy.prepare import network_input

    if calibration_frames < 1 or check_frames < 1:
        raise ValueError(f"--calibration-frames {calibration_frames} / --check-frames {check_frames}: both must be ≥ 1")
    root = pathlib.Path(path)
    if not root.exists():
        raise ValueError(f"--calibration {root}: no such file or folder")

    def prepare(img: np.ndarray) -> np.ndarray:
        return network_input(img, height, width, crop).transpose(2, 0, 1)

    try:
        if _is_dataset_root(root):
            from borejax.data.folders import training_scenes, validation_items

            scenes = training_scenes(root, "train")
            files = [f for s in scenes for f in s.frames]
            calib = [prepare(dio.read_image(files[i])) for i in _evenly(len(files), calibration_frames)]
            items = validation_items(root, depth_scale=depth_scale)
            if not items:
                raise ValueError(f"--calibration {root}: the validation scenes (training/val.txt) hold no frames")
            chosen = [items[i] for i in _evenly(len(items), check_frames)]
            loaded = [it.load() for it in chosen]
            return QuantFrames(str(root), np.stack(calib), np.stack([prepare(x["img"]) for x in loaded]),
                               [it.name for it in chosen], [np.asarray(x["depth"], np.float32) for x in loaded])
        total = count_frames(root)
        frames = list(iter_frames(root)) if total is None else None
        if frames is not None:
            total = len(frames)
        try:
            calib_idx, check_idx = _split_indices(total, calibration_frames, check_frames)
        except ValueError as exc:
            raise ValueError(f"--calibration {root}: {exc}") from None
        wanted = set(calib_idx) | set(check_idx)
        got: dict[int, tuple[str, np.ndarray]] = {}
        source: Iterator = iter(frames) if frames is not None else iter_frames(root)
        for k, (name, img) in enumerate(source):
            if k in wanted:
                got[k] = (name, prepare(img))
            if len(got) == len(wanted):
                break
        calib_idx = [i for i in calib_idx if i in got]
        check_idx = [i for i in check_idx if i in got]
        if not calib_idx or not check_idx:
            raise ValueError(f"--calibration {root}: read {len(got)} frames, needs at least 2")
        return QuantFrames(str(root), np.stack([got[i][1] for i in calib_idx]),
                           np.stack([got[i][1] for i in check_idx]), [got[i][0] for i in check_idx])
    except (UserError, DataError) as exc:
        raise ValueError(f"--calibration: {str(exc).removeprefix('--input: ').removeprefix('--input ')}") from None


# ----------------------------------------------------------------------------------------------
# quantization


def float_tail_nodes(model: onnx.ModelProto) -> list[str]:
    """The Conv / MatMul nodes after the graph's last Resize: the decoder's full-resolution stage
    and the disparity head. They stay float in both presets: their error reaches depth with no
    later layer to average it away, and at few channels and full resolution int8 gains little
    while the Q/DQ of their large tensors costs what it gains (docs/export.md: the figures)."""
    nodes = list(model.graph.node)
    last_resize = max((i for i, n in enumerate(nodes) if n.op_type == "Resize"), default=-1)
    return [n.name for n in nodes[last_resize + 1:] if n.op_type in ("Conv", "MatMul")]


def activation_matmuls(model: onnx.ModelProto) -> list[str]:
    """MatMul nodes whose second input is not a weight: the attention's token products. They stay
    float unless the preset says otherwise (``onnxruntime.quantization``'s ``MatMulConstBOnly``
    applies to its QOperator format only, so QDQ needs them excluded by name)."""
    inits = {t.name for t in model.graph.initializer}
    return [n.name for n in model.graph.node if n.op_type == "MatMul" and n.input[1] not in inits]


def _ort_basic(model: onnx.ModelProto, tmp: pathlib.Path) -> pathlib.Path:
    """The graph after onnxruntime's *basic* offline optimizations (constant folding, Conv + bias
    Add fusion, ...: plain ONNX ops only, nothing runtime-specific), which
    ``onnxruntime.quantization`` asks for first: a Conv that carries its bias gets its int32 bias
    inside the int8 kernel instead of a separate float Add after a DequantizeLinear."""
    from onnxruntime.quantization.shape_inference import quant_pre_process

    src, dst = tmp / "fp32.onnx", tmp / "fp32_basic.onnx"
    onnx.save_model(model, src)
    quant_pre_process(str(src), str(dst), skip_symbolic_shape=True)
    return dst


def quantize_int8(
    model: onnx.ModelProto,
    calibration: np.ndarray,
    preset: str | Int8Preset = "cpu",
    *,
    method: str = "minmax",
    exclude: Sequence[str] | None = None,
    progress: bool = True,
) -> onnx.ModelProto:
    """A QDQ int8 copy of the float32 DepthNet graph ``model``, calibrated on ``calibration``
    ((N, 3, H, W) float32 frames), for ``preset`` (a name in :data:`PRESETS`, or a variant of one
    made with ``dataclasses.replace``). ``exclude``: node names to keep float (default
    :func:`float_tail_nodes`)."""
    import tempfile

    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
    from tqdm import tqdm

    if not isinstance(preset, Int8Preset) and preset not in PRESETS:
        raise ValueError(f"--int8 {preset}: expected one of {', '.join(PRESETS)}")
    if method not in CALIBRATION_METHODS:
        raise ValueError(f"--calibration-method {method}: expected one of {', '.join(CALIBRATION_METHODS)}")
    p = preset if isinstance(preset, Int8Preset) else PRESETS[preset]
    from borejax.export.onnx import INPUT_NAME

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.bar = tqdm(total=len(calibration), unit="frame", desc=f"calibrating int8 ({method})",
                            disable=not progress)
            self.k = 0

        def get_next(self):
            if self.k >= len(calibration):
                self.bar.close()
                return None
            self.k += 1
            self.bar.update(1)
            return {INPUT_NAME: np.ascontiguousarray(calibration[self.k - 1:self.k], np.float32)}

    if any(not n.name for n in model.graph.node):  # exclusions address nodes by name
        from borejax.export.graph import name_nodes

        named = onnx.ModelProto()
        named.CopyFrom(model)
        name_nodes(named.graph)
        model = named
    extra = {
        "ActivationSymmetric": p.activation_symmetric,
        "WeightSymmetric": True,
        "QuantizeBias": p.quantize_bias,
        "AddQDQPairToWeight": p.weight_qdq_pair,
        "OpTypesToExcludeOutputQuantization": list(p.float_output_ops),
        "QDQOpTypePerChannelSupportToAxis": {"MatMul": 1},
    }
    if method == "percentile":
        extra["CalibPercentile"] = 99.999
    with tempfile.TemporaryDirectory(prefix="borejax-int8-") as tmp:
        src, dst = _ort_basic(model, pathlib.Path(tmp)), pathlib.Path(tmp) / "int8.onnx"
        basic = onnx.load(str(src))
        skip = list(float_tail_nodes(basic) if exclude is None else exclude)
        if not p.activation_matmuls:
            skip += activation_matmuls(basic)
        quantize_static(
            str(src), str(dst), Reader(), quant_format=QuantFormat.QDQ, op_types_to_quantize=list(p.op_types),
            per_channel=True, reduce_range=p.reduce_range,
            activation_type=QuantType.QUInt8 if p.activation_type == "uint8" else QuantType.QInt8,
            weight_type=QuantType.QInt8, nodes_to_exclude=skip,
            calibrate_method={"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
                              "percentile": CalibrationMethod.Percentile}[method],
            extra_options=extra)
        out = onnx.load(str(dst))
    if p.name == "tensorrt":
        _float_consumers_read_float(out)
    return out


def _float_consumers_read_float(model: onnx.ModelProto) -> None:
    """Q/DQ on the inputs of Conv and MatMul only: where onnxruntime's quantizer lets another
    consumer of the same tensor (a residual Add, a Reshape) read the DequantizeLinear output, that
    consumer reads the float tensor again, so TensorRT sees Q/DQ exactly where it fuses them."""
    producer = {o: n for n in model.graph.node for o in n.output}
    inits = {t.name for t in model.graph.initializer}
    for n in model.graph.node:
        if n.op_type in ("Conv", "MatMul"):
            continue
        for k, name in enumerate(n.input):
            dq = producer.get(name)
            if dq is None or dq.op_type != "DequantizeLinear" or dq.input[0] in inits:
                continue
            q = producer.get(dq.input[0])
            if q is not None and q.op_type == "QuantizeLinear":
                n.input[k] = q.input[0]


# ----------------------------------------------------------------------------------------------
# accuracy


def depth_agreement(depth: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """How close ``depth`` is to the reference depth ``ref`` (both positive, same shape): AbsRel
    mean(|d − r| / r), δ1 (share of pixels with max(d/r, r/d) < 1.25) and the max relative error."""
    d = np.asarray(depth, np.float64)
    r = np.asarray(ref, np.float64)
    rel = np.abs(d - r) / np.maximum(r, 1e-12)
    ratio = np.maximum(d / np.maximum(r, 1e-12), r / np.maximum(d, 1e-12))
    return {"abs_rel": float(rel.mean()), "delta1": float((ratio < 1.25).mean()), "max_rel": float(rel.max())}


_LEVELS = {
    "all": "onnxruntime CPU with all graph optimizations (its fused kernels on this host)",
    "basic": "onnxruntime CPU with basic graph optimizations (Q/DQ computed exactly, as TensorRT's "
             "int8 kernels accumulate in int32)",
}


def accuracy(copy: onnx.ModelProto, fp32: onnx.ModelProto, frames: QuantFrames, *, level: str = "all",
             threads: int | None = None) -> dict[str, Any]:
    """Depth of ``copy`` (an int8 or float16 graph, run by onnxruntime at optimization ``level``)
    against ``fp32``'s on the held-out check frames, and both against GT depth when ``frames`` has
    it (median scaled, as ``borejax.evaluate``)."""
    from borejax.export.onnx import INPUT_NAME, ort_session

    outs = []
    for m, lvl in ((fp32, "all"), (copy, level)):
        sess = ort_session(m, threads=threads, level=lvl)
        outs.append(np.concatenate([sess.run(None, {INPUT_NAME: frames.check[k:k + 1]})[0]
                                    for k in range(len(frames.check))]))
    ref, got = outs
    if not np.isfinite(got).all():
        return {"finite": False, "frames": len(frames.check), "source": frames.source}
    report: dict[str, Any] = {"finite": True, "frames": len(frames.check), "source": frames.source,
                              "check_names": list(frames.check_names),
                              "checked_with": _LEVELS[level], "vs_fp32": depth_agreement(got, ref)}
    if frames.check_gt is not None:
        from borejax.metrics import depth_errors

        report["vs_gt"] = {}
        for name, d in (("fp32", ref), ("copy", got)):
            per = [depth_errors(gt[None], d[k, 0][None], "folder") for k, gt in enumerate(frames.check_gt)]
            report["vs_gt"][name] = {key: float(np.mean([p[key] for p in per])) for key in per[0]}
    return report
