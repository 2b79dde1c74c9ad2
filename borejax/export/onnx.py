"""DepthNet → ONNX (opset 17) for ONNX Runtime and TensorRT, checked before it is kept.

The exported graph takes ``image``: float32 (N, 3, H, W), RGB in [0, 1] and returns ``depth``:
float32 (N, 1, H, W), metres up to the model's scale. ImageNet normalisation and the NCHW ↔ NHWC
transposes are inside the graph, so a deployment feeds raw frames. The route is jax2onnx at opset
17 (the highest opset TensorRT 8.6 parses; jax2onnx defaults to 23), followed by the clean-up of
``borejax.export.graph``: ONNX Runtime's basic offline level for the generic part (constant and
BatchNorm folding, Transposes), then DepthNet's own fusions (LayerNormalization, HardSwish, GELU,
MatMul for Einsum, Resize and Pad for the decoder's upsampling and reflection padding).

Before a file is kept: ``onnx.checker`` (full check), a list of the op types against
``tensorrt_ops.txt`` (ops that TensorRT 8.6 and 10 parse) and an ONNX Runtime run compared with
the jitted JAX model (max relative error on depth ≤ ``rtol``, 1e-4 by default). The file is written
under a temporary name and renamed, and weights are stored inside it (one self-contained file).

Library use::

    from borejax.checkpoint import load_variables
    from borejax.export.onnx import export_depthnet
    variables, meta = load_variables("runs/nyu")
    report = export_depthnet(variables, encoder=meta["encoder"], height=256, width=320,
                             output="depthnet.onnx", dynamic_batch=True, fp16=True)
"""

from __future__ import annotations

import contextlib
import logging
import os
import pathlib
import tempfile
import time
from typing import Any, Callable, Mapping

import numpy as np
import onnx
from onnx import helper

from borejax import input_size
from borejax.export import graph as graph_opt

__all__ = [
    "OPSET",
    "INPUT_NAME",
    "OUTPUT_NAME",
    "ExportError",
    "tensorrt_ops",
    "check_tensorrt_compat",
    "depth_graph_fn",
    "trace_onnx",
    "ort_session",
    "run_onnx",
    "set_io_shapes",
    "to_float16",
    "relative_error",
    "save_atomic",
    "export_depthnet",
]

OPSET = 17
INPUT_NAME = "image"
OUTPUT_NAME = "depth"
_TRT_OPS_FILE = pathlib.Path(__file__).with_name("tensorrt_ops.txt")


class ExportError(RuntimeError):
    """The exported graph failed a check (checker, TensorRT op list, parity); nothing was written."""


def tensorrt_ops(path: str | os.PathLike | None = None) -> frozenset[str]:
    """The ONNX op types that TensorRT 8.6 and 10.x parse (``tensorrt_ops.txt``)."""
    text = pathlib.Path(path or _TRT_OPS_FILE).read_text()
    return frozenset(line.split("#", 1)[0].strip() for line in text.splitlines()
                     if line.split("#", 1)[0].strip())


def check_tensorrt_compat(model: onnx.ModelProto, allowed: frozenset[str] | None = None, *,
                          symmetric_int8: bool = True) -> list[str]:
    """Problems that would stop the TensorRT ONNX parser (empty list: none found).

    Checks the op types against the list, the opset, non-default domains and the per-op
    restrictions of onnx-tensorrt that an exporter can violate: Conv / ConvTranspose weights,
    Slice / Squeeze / Unsqueeze axes, Pad pads, Resize scales and TopK's K must be constants (Conv
    weights may be a constant behind DequantizeLinear, or QuantizeLinear + DequantizeLinear: the
    explicit-quantization forms); Pad without an axes input and in constant / reflect / edge mode;
    Resize nearest / linear with a supported coordinate transformation; Einsum without ellipsis;
    Q/DQ scales and zero points constant and, with ``symmetric_int8``, int8 with zero point 0
    (TensorRT's only int8 quantization).
    """
    allowed = tensorrt_ops() if allowed is None else allowed
    problems = []
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), None)
    if opset is None or opset > OPSET:
        problems.append(f"default-domain opset is {opset}; TensorRT 8.6 parses up to {OPSET}")
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    consts = set(inits) | {o for n in g.node if n.op_type == "Constant" for o in n.output}
    producer = {o: n for n in g.node for o in n.output}

    def constant(name: str) -> bool:  # a constant, possibly behind Q/DQ of constant parameters
        n = producer.get(name)
        if name in consts:
            return True
        return (n is not None and n.op_type in ("QuantizeLinear", "DequantizeLinear")
                and all(i in consts for i in n.input[1:] if i) and constant(n.input[0]))

    for n in g.node:
        where = f"{n.op_type} node {n.name or n.output[0]!r}"
        if n.domain not in ("", "ai.onnx"):
            problems.append(f"{where}: custom domain {n.domain!r}")
            continue
        if n.op_type not in allowed:
            problems.append(f"{where}: op type not in the TensorRT list {_TRT_OPS_FILE.name}")
        if n.op_type in ("Conv", "ConvTranspose") and not constant(n.input[1]):
            problems.append(f"{where}: weights {n.input[1]!r} are not an initializer")
        if n.op_type in ("QuantizeLinear", "DequantizeLinear"):
            if not all(i in consts for i in n.input[1:] if i):
                problems.append(f"{where}: scale / zero point are not constant")
            elif symmetric_int8:
                zp = inits.get(n.input[2]) if len(n.input) > 2 and n.input[2] else None
                if zp is None or zp.data_type != onnx.TensorProto.INT8 or np.any(onnx.numpy_helper.to_array(zp)):
                    problems.append(f"{where}: TensorRT takes int8 Q/DQ with zero point 0 only")
        if n.op_type == "Slice" and len(n.input) > 3 and n.input[3] and n.input[3] not in consts:
            problems.append(f"{where}: axes are not constant")
        if n.op_type in ("Squeeze", "Unsqueeze") and len(n.input) > 1 and n.input[1] not in consts:
            problems.append(f"{where}: axes are not constant")
        if n.op_type == "TopK" and n.input[1] not in consts:
            problems.append(f"{where}: K is not constant")
        if n.op_type == "Pad":
            mode = next((helper.get_attribute_value(a) for a in n.attribute if a.name == "mode"), b"constant")
            if n.input[1] not in consts:
                problems.append(f"{where}: pads are not constant")
            if len(n.input) > 3 and n.input[3]:
                problems.append(f"{where}: an axes input (TensorRT < 10.4 cannot parse it)")
            if (mode.decode() if isinstance(mode, bytes) else mode) not in ("constant", "reflect", "edge"):
                problems.append(f"{where}: pad mode {mode!r}")
        if n.op_type == "Resize":
            attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in attrs.items()}
            if attrs.get("mode", "nearest") not in ("nearest", "linear"):
                problems.append(f"{where}: resize mode {attrs.get('mode')!r}")
            if attrs.get("coordinate_transformation_mode", "half_pixel") not in (
                    "half_pixel", "pytorch_half_pixel", "tf_half_pixel_for_nn", "asymmetric", "align_corners"):
                problems.append(f"{where}: coordinate_transformation_mode {attrs['coordinate_transformation_mode']!r}")
            if not any(i in consts for i in n.input[2:] if i):
                problems.append(f"{where}: scales / sizes are not constant")
        if n.op_type == "Einsum":
            eq = helper.get_attribute_value(n.attribute[0])
            if "..." in (eq.decode() if isinstance(eq, bytes) else eq):
                problems.append(f"{where}: Einsum with ellipsis")
    return problems


def depth_graph_fn(model: Any, variables: Mapping[str, Any]) -> Callable:
    """image (N, 3, H, W) RGB [0, 1] → depth (N, 1, H, W): what the ONNX graph computes."""
    import jax.numpy as jnp

    from borejax.models import normalize_image

    def depth_nchw(image):
        x = normalize_image(jnp.transpose(image, (0, 2, 3, 1)))
        depth = model.apply(variables, x)
        return jnp.transpose(depth, (0, 3, 1, 2))

    return depth_nchw


@contextlib.contextmanager
def _quiet_ir_serializer():
    """Silence onnx_ir's per-value "value type ... is not known" warnings while jax2onnx serialises:
    they concern shape constants whose type ONNX infers anyway (the graph is checked afterwards),
    and a DepthNet export prints hundreds of them."""
    logger = logging.getLogger("onnx_ir.serde")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def trace_onnx(fn: Callable, input_shape: tuple[int, int, int, int], *, dynamic_batch: bool = False,
               opset: int = OPSET, optimize: bool = True) -> onnx.ModelProto:
    """jax2onnx trace of ``fn`` (one NCHW float32 input) → ModelProto named image → depth.

    jax2onnx's own optimizer passes run during the trace (it has no public option to skip them;
    on DepthNet they are most of the trace time). It lowers ``jax.nn.softmax`` over one axis
    only: a model softmaxes its tokens flattened onto one axis, as MPViT's FactorAtt does."""
    from jax2onnx import to_onnx

    spec = (("N",) if dynamic_batch else (int(input_shape[0]),)) + tuple(int(d) for d in input_shape[1:])
    with _quiet_ir_serializer():
        model = to_onnx(fn, [spec], opset=opset, model_name="borejax_depthnet",
                        input_names=[INPUT_NAME], output_names=[OUTPUT_NAME])
    if optimize:
        model = graph_opt.optimize(model)
    model.producer_name = "borejax"
    return model


def set_io_shapes(model: onnx.ModelProto, batch: int | str, height: int, width: int) -> None:
    """Declare ``image`` (batch, 3, H, W) and ``depth`` (batch, 1, H, W) (a str batch is symbolic)."""
    for vi, channels in ((model.graph.input[0], 3), (model.graph.output[0], 1)):
        shape = vi.type.tensor_type.shape
        shape.ClearField("dim")
        for d in (batch, channels, height, width):
            dim = shape.dim.add()
            if isinstance(d, str):
                dim.dim_param = d
            else:
                dim.dim_value = int(d)


def ort_session(model: onnx.ModelProto | str | os.PathLike, *, threads: int | None = None,
                level: str = "all", profile_prefix: str | None = None, spinning: bool = True):
    """An ONNX Runtime CPU session (``threads`` intra-op threads; ``level`` basic/extended/all).

    ``spinning=False`` stops idle intra-op threads from busy-waiting between runs: needed when
    several sessions share one process (a benchmark interleaving them), where spinning threads of
    one slow the others."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    so.graph_optimization_level = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[level]
    if not spinning:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    src = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])


def run_onnx(model: onnx.ModelProto | str | os.PathLike, image: np.ndarray, *, threads: int | None = None) -> np.ndarray:
    """Run the graph once on ``image`` (N, 3, H, W) float32 → depth (N, 1, H, W)."""
    sess = ort_session(model, threads=threads)
    return sess.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(image, np.float32)})[0]


def relative_error(pred: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """Element-wise |pred − ref| / |ref| (max and mean) and the max absolute error."""
    pred = np.asarray(pred, np.float64)
    ref = np.asarray(ref, np.float64)
    rel = np.abs(pred - ref) / np.maximum(np.abs(ref), 1e-12)
    return {"max_rel": float(rel.max()), "mean_rel": float(rel.mean()),
            "max_abs": float(np.abs(pred - ref).max())}


# ----------------------------------------------------------------------------------------------
# float16 copy


def to_float16(model: onnx.ModelProto) -> onnx.ModelProto:
    """A float16 copy through onnxruntime's float16 converter.

    Weights and activations become float16; values beyond float16's range are clamped to ±65504
    (and nonzero ones below its smallest subnormal to ±5.96e-8) instead of becoming inf or 0;
    ``image`` and ``depth`` stay float32 (``keep_io_types``: a Cast at each end), so callers feed
    the same arrays as to the fp32 file; onnxruntime's list of ops that misbehave in float16
    (DEFAULT_OP_BLOCK_LIST: Range, Min, Max, Upsample, ...) runs in float32 between Casts. Inputs
    that are sizes or scales (Resize's) stay float32 whatever the precision.
    """
    from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16

    m = onnx.ModelProto()
    m.CopyFrom(model)
    m = convert_float_to_float16(m, keep_io_types=True, op_block_list=list(DEFAULT_OP_BLOCK_LIST))
    graph_opt.toposort(m.graph)  # the converter appends its Casts at the end of the node list
    return m


# ----------------------------------------------------------------------------------------------
# writing


def save_atomic(model: onnx.ModelProto, path: str | os.PathLike) -> pathlib.Path:
    """Write one self-contained .onnx file via a temporary name in the same folder, then rename."""
    path = pathlib.Path(path)
    from borejax.data.io import umask_mode

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, umask_mode())  # mkstemp's 0600 would follow the file to the board
    os.close(fd)
    try:
        onnx.save_model(model, tmp, save_as_external_data=False)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def _listing(problems: list[str], most: int = 12) -> str:
    more = f"\n  ... and {len(problems) - most} more" if len(problems) > most else ""
    return "\n  ".join(problems[:most]) + more


def _check_output_path(path: pathlib.Path) -> None:
    if path.suffix != ".onnx":
        raise ValueError(f"--output {path}: expected a file name ending in .onnx")
    parent = path.parent if str(path.parent) else pathlib.Path(".")
    if not parent.is_dir():
        raise ValueError(f"--output {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"--output {path}: folder {parent} is not writable")


def export_depthnet(
    variables: Mapping[str, Any],
    *,
    encoder: str = "mpvit_tiny",
    height: int,
    width: int,
    output: str | os.PathLike,
    dynamic_batch: bool = False,
    batch_size: int = 1,
    fp16: bool = False,
    int8: str | None = None,
    calibration: str | os.PathLike | None = None,
    calibration_frames: int = 32,
    check_frames: int = 16,
    calibration_method: str = "minmax",
    int8_max_abs_rel: float = 0.01,
    crop: bool = False,
    gt_depth_scale: float = 5000.0,
    rtol: float = 1e-4,
    seed: int = 0,
    log: Callable[[str], None] | None = print,
    progress: bool = True,
) -> dict[str, Any]:
    """Export a DepthNet to ``output`` (and ``<stem>_fp16.onnx`` with ``fp16``, ``<stem>_int8_<preset>.onnx``
    with ``int8``) after the checks.

    Args:
      variables: DepthNet variables (``params``, ``batch_stats``).
      height, width: network input size, multiples of 32.
      dynamic_batch: symbolic batch dimension ``N``; otherwise the batch is ``batch_size``.
      int8: a preset of ``borejax.export.quantize.PRESETS`` ("cpu", "tensorrt"): also write a QDQ
        int8 copy, calibrated on ``calibration_frames`` frames of ``calibration`` (images, a video or
        an SC-Depth root) with ``calibration_method``, and checked on ``check_frames`` others: its
        AbsRel against float32 depth must be ≤ ``int8_max_abs_rel``.
      crop, gt_depth_scale: how calibration frames are prepared (``borejax.infer --crop``) and the
        png scale of a dataset root's GT depth.
      rtol: max element-wise relative error on depth, ONNX Runtime vs jitted JAX.

    Returns:
      a report dict: paths, op counts, node count, parity errors, fp16 / int8 accuracy, timings.
      Each low-precision copy gets its accuracy as JSON beside it (``<copy stem>.json``).

    Raises:
      ValueError for bad arguments (size, output path, calibration data), ExportError when a check
      fails (nothing is written then).
    """
    from borejax.data.io import write_json
    from borejax.export import quantize
    from borejax import ops
    from borejax.models import DepthNet

    say = log or (lambda _msg: None)
    output = pathlib.Path(output)
    _check_output_path(output)
    for flag, v in (("--height", height), ("--width", width)):
        if msg := input_size.problem(flag, v):
            raise ValueError(msg)
    if batch_size < 1:
        raise ValueError(f"--batch-size {batch_size}: must be ≥ 1")
    if int8 is not None and int8 not in quantize.PRESETS:
        raise ValueError(f"--int8 {int8}: expected one of {', '.join(quantize.PRESETS)}")
    if int8 is not None and calibration is None:
        raise ValueError("--int8 needs --calibration PATH (a folder of images, a video or an SC-Depth dataset root)")
    if calibration_method not in quantize.CALIBRATION_METHODS:
        raise ValueError(f"--calibration-method {calibration_method}: expected one of "
                         f"{', '.join(quantize.CALIBRATION_METHODS)}")
    if not int8_max_abs_rel > 0:
        raise ValueError(f"--int8-max-abs-rel {int8_max_abs_rel}: must be > 0")
    frames = None
    if calibration is not None:
        frames = quantize.frames_for_quantization(calibration, height, width, calibration_frames=calibration_frames,
                                                  check_frames=check_frames, crop=crop, depth_scale=gt_depth_scale)
        say(f"calibration data {frames.source}: {len(frames.calibration)} calibration frames, "
            f"{len(frames.check)} held-out check frames" + (" with GT depth" if frames.check_gt else ""))
    model = DepthNet(encoder=encoder, ops=ops.PLAIN)  # one ONNX node per conv / matmul
    fn = depth_graph_fn(model, variables)
    report: dict[str, Any] = {"output": str(output), "opset": OPSET, "height": height, "width": width,
                              "dynamic_batch": dynamic_batch, "encoder": encoder}

    t0 = time.perf_counter()
    say(f"tracing DepthNet({encoder}) at {height}x{width} with jax2onnx (opset {OPSET})...")
    onnx_model = trace_onnx(fn, (batch_size, 3, height, width), dynamic_batch=dynamic_batch, optimize=False)
    report["op_counts_traced"] = graph_opt.op_counts(onnx_model)
    # The clean-up is not optional: the traced graph computes conv weights with Transposes,
    # which the TensorRT parser rejects.
    onnx_model = graph_opt.optimize(onnx_model)
    set_io_shapes(onnx_model, "N" if dynamic_batch else batch_size, height, width)
    report["export_s"] = time.perf_counter() - t0
    try:
        onnx.checker.check_model(onnx_model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"onnx.checker rejected the exported graph: {exc}") from exc
    problems = check_tensorrt_compat(onnx_model)
    if problems:
        raise ExportError("graph is not TensorRT-parseable:\n  " + _listing(problems))
    report["op_counts"] = graph_opt.op_counts(onnx_model)
    report["nodes"] = len(onnx_model.graph.node)

    # Parity: a batch of 2 for a symbolic batch (checks that the batch really is free).
    n_check = 2 if dynamic_batch else batch_size
    image = np.random.default_rng(seed).uniform(0.0, 1.0, (n_check, 3, height, width)).astype(np.float32)
    t0 = time.perf_counter()
    from borejax.predict import depth_forward

    # The reference is the model as trained and served in JAX (on CPU its depthwise convs run as
    # shifted sums, not the grouped convs in the graph: an independent implementation).
    depth_jax = np.asarray(depth_forward()(model, variables, np.transpose(image, (0, 2, 3, 1))))
    depth_jax = np.transpose(depth_jax, (0, 3, 1, 2))
    depth_ort = run_onnx(onnx_model, image)
    report["check_s"] = time.perf_counter() - t0
    if depth_ort.shape != (n_check, 1, height, width):
        raise ExportError(f"ONNX Runtime returned depth of shape {depth_ort.shape}, expected "
                          f"{(n_check, 1, height, width)}")
    err = relative_error(depth_ort, depth_jax)
    report["parity"] = err
    say(f"onnxruntime vs JAX on depth: max rel {err['max_rel']:.2e}, mean rel {err['mean_rel']:.2e}")
    if not np.isfinite(depth_ort).all() or err["max_rel"] > rtol:
        raise ExportError(f"onnxruntime and JAX disagree: max relative depth error {err['max_rel']:.3e} "
                          f"> {rtol:g}; the file was not written")

    copies: list[tuple[str, onnx.ModelProto, dict]] = []  # (name suffix, graph, accuracy)
    if fp16:
        fp16_model = to_float16(onnx_model)
        onnx.checker.check_model(fp16_model, full_check=True)
        problems = check_tensorrt_compat(fp16_model)
        if problems:
            raise ExportError("the float16 graph is not TensorRT-parseable:\n  " + _listing(problems))
        depth_16 = run_onnx(fp16_model, image)
        if not np.isfinite(depth_16).all():
            raise ExportError("the float16 copy produced non-finite depth; it was not written")
        report["fp16_vs_fp32"] = relative_error(depth_16, depth_ort)
        e = report["fp16_vs_fp32"]
        say(f"float16 copy vs float32: max rel {e['max_rel']:.2e}, mean rel {e['mean_rel']:.2e}")
        acc = quantize.accuracy(fp16_model, onnx_model, frames) if frames is not None else {
            "source": "random images (no --calibration)", "frames": int(len(image)), "finite": True,
            "vs_fp32": quantize.depth_agreement(depth_16, depth_ort)}
        copies.append(("_fp16", fp16_model, {"precision": "fp16", **acc}))
    if int8 is not None:
        t0 = time.perf_counter()
        say(f"int8 ({int8} preset, {calibration_method} calibration) on {len(frames.calibration)} frames...")
        int8_model = quantize.quantize_int8(onnx_model, frames.calibration, int8, method=calibration_method,
                                            progress=progress)
        try:
            onnx.checker.check_model(int8_model, full_check=True)
        except onnx.checker.ValidationError as exc:
            raise ExportError(f"onnx.checker rejected the int8 graph: {exc}") from exc
        # The cpu preset's uint8 Q/DQ are for onnxruntime; its other ops must still parse.
        problems = check_tensorrt_compat(int8_model, symmetric_int8=int8 == "tensorrt")
        if problems:
            raise ExportError("the int8 graph is not TensorRT-parseable:\n  " + _listing(problems))
        acc = quantize.accuracy(int8_model, onnx_model, frames, level=quantize.PRESETS[int8].check_level)
        report["int8_s"] = time.perf_counter() - t0
        if not acc["finite"]:
            raise ExportError("the int8 copy produced non-finite depth; nothing was written")
        e = acc["vs_fp32"]
        say(f"int8 copy vs float32 on {acc['frames']} held-out frames: AbsRel {e['abs_rel']:.4f}, "
            f"delta1 {e['delta1']:.4f}")
        if e["abs_rel"] > int8_max_abs_rel:
            raise ExportError(
                f"the int8 copy's depth is off float32's by AbsRel {e['abs_rel']:.4f} on {acc['frames']} held-out "
                f"frames, over --int8-max-abs-rel {int8_max_abs_rel:g}; nothing was written (try "
                f"--calibration-method percentile, more --calibration-frames, or frames closer to the deployment's)")
        copies.append((f"_int8_{int8}", int8_model, {
            "precision": "int8", "preset": int8, "calibration_method": calibration_method,
            "calibration_frames": int(len(frames.calibration)), "max_abs_rel": int8_max_abs_rel,
            "op_counts": graph_opt.op_counts(int8_model), **acc}))

    save_atomic(onnx_model, output)
    report["bytes"] = output.stat().st_size
    say(f"wrote {output} ({report['bytes'] / 2**20:.1f} MiB, {report['nodes']} nodes)")
    for suffix, copy, acc in copies:
        path = output.with_name(output.stem + suffix + ".onnx")
        save_atomic(copy, path)
        acc = {"file": path.name, "fp32_file": output.name, **acc}
        write_json(path.with_suffix(".json"), acc, sort_keys=True)
        key = suffix.lstrip("_").split("_")[0]
        report[f"{key}_output"] = str(path)
        report[f"{key}_accuracy"] = acc
        say(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB) and {path.with_suffix('.json').name}")
    return report
