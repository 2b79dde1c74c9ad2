"""Clean-up of an exported DepthNet graph: a maintained optimizer plus DepthNet's own fusions.

jax2onnx writes a faithful but literal graph: NHWC activations with a Transpose pair around every
Conv, BatchNormalization after each bias-free Conv, index constants behind Cast nodes, the layer
norm, GELU and HardSwish as their elementwise formulas, Einsums, and the decoder's upsampling and
reflection padding as dozens of slices. ``optimize`` leaves the generic part to libraries:

- ONNX Runtime's *basic* offline level (``library_cleanup``): constant folding, BatchNorm into
  Conv, Transpose pushing and cancelling, Identity / no-op elimination. Its output uses standard
  ONNX ops only and does not depend on the host (the *extended* and *all* levels write
  onnxruntime-only fused ops that TensorRT cannot parse, and are never used here);
- onnx_ir's passes: dead nodes and initializers, unused opset imports;

and keeps the rewrites that are about this model, each for TensorRT parsing or ONNX Runtime
speed (``borejax.export.fusions``, ``borejax.export.regions``): LayerNormalization, HardSwish,
GELU in the form runtimes fuse, MatMul for Einsum, Softmax on the last axis, one Resize / one
Pad for the decoder's upsampling and reflection padding, and, with a symbolic batch, run-time
shape arithmetic made constant (``resolve_batch_shapes``). All are exact up to float rounding.
"""

from __future__ import annotations

import collections
import os
import tempfile

import numpy as np
import onnx
from onnx import helper

from borejax.export import _graph as gu
from borejax.export import fusions, regions
from borejax.export._graph import toposort

__all__ = [
    "optimize",
    "library_cleanup",
    "resolve_batch_shapes",
    "name_nodes",
    "op_counts",
    "toposort",
]

# Before the library pass: patterns that ONNX Runtime's folding and Transpose moves would break up.
_BEFORE_LIBRARY = (fusions.fuse_layernorm, fusions.canonical_gelu, fusions.einsum_to_matmul,
                   fusions.softmax_last_axis, fusions.fuse_hardswish)
# After it: patterns that appear only once constants are folded and Transposes moved away.
_AFTER_LIBRARY = (regions.fuse_resize_and_pad, regions.merge_resizes, regions.merge_pads,
                  regions.transposes_below_resize_and_pad)


def op_counts(model: onnx.ModelProto) -> dict[str, int]:
    """Histogram of op types of the main graph."""
    return dict(collections.Counter(n.op_type for n in model.graph.node))


def library_cleanup(model: onnx.ModelProto) -> onnx.ModelProto:
    """The generic clean-up: ONNX Runtime's basic level, saved offline, then onnx_ir's removal of
    dead nodes, initializers and opset imports (ONNX Runtime keeps them, and lists every domain it
    knows)."""
    import onnx_ir as ir
    import onnxruntime as ort
    from onnx_ir.passes import common as ir_passes

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    so.log_severity_level = 3  # its shape-merge warnings concern shapes re-inferred afterwards
    with tempfile.TemporaryDirectory(prefix="borejax-onnx-") as tmp:
        so.optimized_model_filepath = os.path.join(tmp, "basic.onnx")
        ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
        out = onnx.load(so.optimized_model_filepath)
    ir_model = ir.serde.deserialize_model(out)
    ir.passes.Sequential(ir_passes.RemoveUnusedNodesPass(), ir_passes.RemoveUnusedOpsetsPass())(ir_model)
    return ir.serde.serialize_model(ir_model)


def _batch_symbolic_input(graph: onnx.GraphProto) -> onnx.ValueInfoProto | None:
    """The single graph input if its first dimension is symbolic and the others static."""
    if len(graph.input) != 1:
        return None
    tt = graph.input[0].type.tensor_type
    dims = list(tt.shape.dim)
    if tt.elem_type != onnx.TensorProto.FLOAT or not dims or dims[0].HasField("dim_value"):
        return None
    if not all(d.HasField("dim_value") for d in dims[1:]):
        return None
    return graph.input[0]


def resolve_batch_shapes(model: onnx.ModelProto, batches: tuple[int, ...] = (1, 2, 3)) -> bool:
    """With a symbolic batch only, jax2onnx computes every reshape target, slice end and upsampling
    index from ``Shape`` at run time. Where such a value does not depend on the batch it becomes a
    constant; a ``Reshape`` target whose one batch-dependent entry is batch·k gets -1 there, and a
    batch-dependent ``Slice`` end that is always the full extent gets INT64_MAX. The values are
    read by running the graph in ONNX Runtime at each of ``batches`` (exact: the graph computes the
    same numbers, only no longer from ``Shape``). The other passes then fold the dead chains and
    can match the upsampling and padding patterns as in a static graph."""
    g = model.graph
    inp = _batch_symbolic_input(g)
    if inp is None:
        return False
    inits = {t.name for t in g.initializer}
    derived: set[str] = set()
    for n in g.node:  # topological order
        ins = [i for i in n.input if i]
        if n.op_type == "Shape" or (ins and all(i in derived or i in inits for i in ins)
                                    and any(i in derived for i in ins)):
            derived.update(n.output)
    uses = [(n, k, name) for n in g.node if not all(o in derived for o in n.output)
            for k, name in enumerate(n.input) if name in derived]
    if not uses:
        return False
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    elem = {vi.name: vi.type.tensor_type.elem_type
            for vi in onnx.shape_inference.infer_shapes(probe, strict_mode=False).graph.value_info}
    wanted = sorted({name for _, _, name in uses})
    data_shape = {}  # Slice data input → name of a probe Shape of it
    for n, k, _ in uses:
        if n.op_type == "Slice" and k == 2 and n.input[0] not in data_shape:
            data_shape[n.input[0]] = f"__probe_shape_{len(data_shape)}"
            probe.graph.node.append(helper.make_node("Shape", [n.input[0]], [data_shape[n.input[0]]]))
    fetch = wanted + list(data_shape.values())
    for name in fetch:
        probe.graph.output.append(helper.make_tensor_value_info(
            name, elem.get(name, onnx.TensorProto.INT64), None))
    from borejax.export.onnx import ort_session  # imports this module: import on use

    rest = [d.dim_value for d in inp.type.tensor_type.shape.dim[1:]]
    rng = np.random.default_rng(0)
    runs = []
    try:
        sess = ort_session(probe, level="disable")
        for b in batches:
            vals = sess.run(fetch, {inp.name: rng.uniform(0, 1, [b, *rest]).astype(np.float32)})
            runs.append(dict(zip(fetch, vals)))
    except Exception:  # noqa: BLE001 - a graph the probe cannot run keeps its shape ops
        return False
    consts = gu.consts(g)
    changed = False
    for n, k, name in uses:
        vals = [r[name] for r in runs]
        value = None
        if all(v.shape == vals[0].shape and np.array_equal(v, vals[0]) for v in vals[1:]):
            value = vals[0]
        elif vals[0].ndim == 1 and all(v.shape == vals[0].shape for v in vals) and vals[0].dtype == np.int64:
            diff = [p for p in range(vals[0].size) if any(v[p] != vals[0][p] for v in vals)]
            if n.op_type == "Reshape" and k == 1 and len(diff) == 1 and -1 not in vals[0] and 0 not in vals[0]:
                p = diff[0]
                if all(v[p] == b * vals[0][p] for v, b in zip(vals, batches)):
                    value = vals[0].copy()
                    value[p] = -1
            elif n.op_type == "Slice" and k == 2:
                axes = consts.get(n.input[3]) if len(n.input) > 3 and n.input[3] else np.arange(vals[0].size)
                steps = consts.get(n.input[4]) if len(n.input) > 4 and n.input[4] else np.ones(vals[0].size, np.int64)
                if axes is not None and steps is not None and all(steps[p] > 0 for p in diff):
                    full = all(v[p] >= r[data_shape[n.input[0]]][axes[p]] for p in diff
                               for v, r in zip(vals, runs))
                    if full:
                        value = vals[0].copy()
                        value[diff] = np.iinfo(np.int64).max
        if value is None:
            continue
        const = gu.unique(g, name + "_static")
        g.initializer.append(onnx.numpy_helper.from_array(np.asarray(value), const))
        n.input[k] = const
        changed = True
    return changed


def name_nodes(graph: onnx.GraphProto) -> None:
    """Give every unnamed node, and every node after the first of a repeated name, a unique name
    (``<op>_<k>``): profiles, TensorRT's layer names and ``onnxruntime.quantization``'s
    ``nodes_to_exclude`` address nodes by name, and the passes create nodes without one."""
    counts = collections.Counter(n.name for n in graph.node if n.name)
    taken = set(counts)
    seen: set[str] = set()
    k = 0
    for n in graph.node:
        if n.name and n.name not in seen:
            seen.add(n.name)
            continue
        while f"{n.op_type}_{k}" in taken:
            k += 1
        n.name = f"{n.op_type}_{k}"
        taken.add(n.name)
        seen.add(n.name)
        k += 1


def _round(model: onnx.ModelProto, passes) -> bool:
    changed = False
    for rewrite in passes:
        changed |= rewrite(model)
    return changed


def optimize(model: onnx.ModelProto, max_rounds: int = 4) -> onnx.ModelProto:
    """The clean-up above on a copy of ``model``; value_info is re-inferred at the end."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    # jax2onnx's value_info and even its declared output shapes can be stale (its Transpose passes
    # rewrite values after recording their NHWC shapes), so shapes are re-inferred from the graph.
    del out.graph.value_info[:]
    for o in out.graph.output:
        o.type.tensor_type.ClearField("shape")
    _round(out, _BEFORE_LIBRARY)
    for _ in range(max_rounds):
        out = library_cleanup(out)
        if resolve_batch_shapes(out):
            out = library_cleanup(out)
        if not _round(out, _AFTER_LIBRARY):
            break
    fusions.fuse_hardswish(out)  # the HardSigmoid form ONNX Runtime left
    toposort(out.graph)
    name_nodes(out.graph)
    del out.graph.value_info[:]
    return onnx.shape_inference.infer_shapes(out, strict_mode=True, data_prop=True)
