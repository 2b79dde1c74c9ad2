"""Graph-level clean-up of an exported ONNX model, in plain ONNX (no runtime-specific ops).

jax2onnx writes a faithful but literal graph: NHWC activations with a Transpose pair around every
Conv, BatchNormalization after each bias-free Conv, index constants behind Cast nodes and, with a
symbolic batch, Shape→Gather chains that only read static dimensions. TensorRT and ONNX Runtime
re-optimise a graph themselves, but a small, static graph parses faster, profiles readably and
leaves less to a parser's luck. The passes here are exact rewrites, up to float rounding (folded
BatchNorm weights, fused LayerNormalization / GELU kernels, one 2-D Resize for two 1-D ones):

- ``fold_constants``: evaluate nodes whose inputs are all constant; fold ``Shape`` (and
  ``Gather``/``Slice`` of a ``Shape``) where the dimensions read are static.
- ``fold_batchnorm``: Conv → BatchNormalization (inference) becomes one Conv with scaled weights.
- ``sink_transposes``: move a Transpose below elementwise ops (unary, or binary with a constant or
  with an equally transposed operand), Concat, Resize and Pad, and cancel Transpose pairs that
  compose to the identity.
- ``fuse_hardswish``: the four-op x·clip(x+3, 0, 6)/6 becomes one ``HardSwish``.
- ``fuse_resize_and_pad``: the literal 2x bilinear upsampling and reflection padding become
  ``Resize`` (linear, half_pixel) and ``Pad`` (reflect), each replacement checked numerically;
  ``merge_resizes`` / ``merge_pads`` join the one-axis Resizes / Pads.
- ``fuse_layernorm``: the decomposed layer norm becomes one ``LayerNormalization`` (opset 17).
- ``einsum_to_matmul``: Einsum becomes Transpose/Reshape + MatMul.
- ``expand_channel_multiplier``: a depthwise Conv with channel multiplier m becomes a channel
  Gather + a multiplier-1 depthwise Conv (what runtimes have fast kernels for).
- ``canonical_gelu``: exact GELU in the Div/Erf form that ONNX Runtime and TensorRT fuse.
- ``collapse_split_transpose_merge`` and ``softmax_last_axis``: Reshape→Transpose→Reshape chains
  become one Transpose, and a Softmax followed by a Transpose runs on the last axis.
- ``explicit_conv_pads``: ``auto_pad`` → explicit ``pads`` (what every parser handles the same way).
- ``eliminate_dead``: drop Identity nodes, unused nodes and initializers.
- ``resolve_batch_shapes`` (symbolic batch only): shape values computed at run time from ``Shape``
  become constants (or -1 / INT64_MAX where they follow the batch), read off ONNX Runtime runs.

``optimize(model)`` runs them to a fixed point.
"""

from __future__ import annotations

import collections

import numpy as np
import onnx
from onnx import helper, numpy_helper

__all__ = [
    "optimize",
    "name_nodes",
    "fold_constants",
    "fold_batchnorm",
    "sink_transposes",
    "fuse_hardswish",
    "fuse_layernorm",
    "einsum_to_matmul",
    "fuse_resize_and_pad",
    "merge_resizes",
    "merge_pads",
    "collapse_split_transpose_merge",
    "softmax_last_axis",
    "expand_channel_multiplier",
    "canonical_gelu",
    "explicit_conv_pads",
    "eliminate_dead",
    "resolve_batch_shapes",
    "op_counts",
    "toposort",
]

# Ops never evaluated at export time (random, or control flow with subgraphs).
_NO_FOLD = {"RandomNormal", "RandomNormalLike", "RandomUniform", "RandomUniformLike", "Multinomial",
            "Bernoulli", "If", "Loop", "Scan"}
# Folding must not blow the file up: keep folded tensors below this many elements.
_MAX_FOLD_ELEMENTS = 1 << 22

_UNARY_ELEMENTWISE = {"Relu", "Elu", "HardSwish", "HardSigmoid", "Sigmoid", "Tanh", "Erf", "Sqrt",
                      "Neg", "Abs", "Exp", "Log", "LeakyRelu", "Softplus", "Reciprocal", "Cast",
                      "Identity", "Floor", "Ceil", "Round", "Sign", "Selu", "Celu"}
_BINARY_ELEMENTWISE = {"Add", "Sub", "Mul", "Div", "Pow", "Max", "Min"}


def op_counts(model: onnx.ModelProto) -> dict[str, int]:
    """Histogram of op types of the main graph."""
    return dict(collections.Counter(n.op_type for n in model.graph.node))


# ----------------------------------------------------------------------------------------------
# helpers


def _consts(graph: onnx.GraphProto) -> dict[str, np.ndarray]:
    return {t.name: numpy_helper.to_array(t) for t in graph.initializer}


def _consumers(graph: onnx.GraphProto) -> dict[str, list[onnx.NodeProto]]:
    users: dict[str, list[onnx.NodeProto]] = collections.defaultdict(list)
    for n in graph.node:
        for i in n.input:
            if i:
                users[i].append(n)
    return users


def _graph_outputs(graph: onnx.GraphProto) -> set[str]:
    return {o.name for o in graph.output}


def _rename_input(graph: onnx.GraphProto, old: str, new: str) -> None:
    for n in graph.node:
        for k, i in enumerate(n.input):
            if i == old:
                n.input[k] = new


def _set_initializer(graph: onnx.GraphProto, name: str, value: np.ndarray) -> None:
    for k, t in enumerate(graph.initializer):
        if t.name == name:
            graph.initializer[k].CopyFrom(numpy_helper.from_array(value, name))
            return
    graph.initializer.append(numpy_helper.from_array(value, name))


def _unique(graph: onnx.GraphProto, base: str) -> str:
    taken = {o for n in graph.node for o in n.output} | {t.name for t in graph.initializer}
    taken |= {i.name for i in graph.input}
    k, name = 0, base
    while name in taken:
        k += 1
        name = f"{base}_{k}"
    return name


def toposort(graph: onnx.GraphProto) -> None:
    """Stable topological order (rewrites may create a node after the consumer of its output)."""
    produced_by = {o: k for k, n in enumerate(graph.node) for o in n.output}
    nodes = list(graph.node)
    state = [0] * len(nodes)  # 0 new, 1 visiting, 2 done
    order: list[int] = []
    for root in range(len(nodes)):
        if state[root]:
            continue
        stack = [(root, iter([produced_by[i] for i in nodes[root].input if i in produced_by]))]
        state[root] = 1
        while stack:
            k, deps = stack[-1]
            nxt = next(deps, None)
            if nxt is None:
                stack.pop()
                state[k] = 2
                order.append(k)
            elif state[nxt] == 0:
                state[nxt] = 1
                stack.append((nxt, iter([produced_by[i] for i in nodes[nxt].input if i in produced_by])))
            elif state[nxt] == 1:
                raise ValueError("ONNX graph has a cycle")
    del graph.node[:]
    graph.node.extend(nodes[k] for k in order)


def _static_shapes(model: onnx.ModelProto) -> dict[str, list[int | None]]:
    """name → dims (None where symbolic) from ONNX shape inference."""
    inferred = onnx.shape_inference.infer_shapes(model, strict_mode=False, data_prop=True)
    shapes: dict[str, list[int | None]] = {}
    g = inferred.graph
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        tt = vi.type.tensor_type
        if not tt.HasField("shape"):
            continue
        shapes[vi.name] = [d.dim_value if d.HasField("dim_value") else None for d in tt.shape.dim]
    for t in g.initializer:
        shapes[t.name] = list(t.dims)
    return shapes


def _inline_constant_nodes(graph: onnx.GraphProto) -> bool:
    changed = False
    keep = []
    for n in graph.node:
        if n.op_type == "Constant" and not n.domain:
            attr = n.attribute[0]
            if attr.name == "value":
                value = numpy_helper.to_array(attr.t)
            elif attr.name in ("value_float", "value_int"):
                value = np.array(helper.get_attribute_value(attr),
                                 np.float32 if attr.name == "value_float" else np.int64)
            elif attr.name in ("value_floats", "value_ints"):
                value = np.array(helper.get_attribute_value(attr),
                                 np.float32 if attr.name == "value_floats" else np.int64)
            else:
                keep.append(n)
                continue
            _set_initializer(graph, n.output[0], value)
            changed = True
        else:
            keep.append(n)
    if changed:
        del graph.node[:]
        graph.node.extend(keep)
    return changed


def _eval_node(node: onnx.NodeProto, inputs: list[np.ndarray | None], opset: int) -> list[np.ndarray]:
    from onnx.reference import ReferenceEvaluator

    names = [f"in{k}" if x is not None else "" for k, x in enumerate(inputs)]
    n = helper.make_node(node.op_type, names, [f"out{k}" for k in range(len(node.output))],
                         domain=node.domain)
    n.attribute.extend(node.attribute)
    feeds = {nm: x for nm, x in zip(names, inputs) if nm}
    g = helper.make_graph(
        [n], "fold",
        [helper.make_tensor_value_info(nm, helper.np_dtype_to_tensor_dtype(x.dtype), x.shape)
         for nm, x in feeds.items()],
        [helper.make_tensor_value_info(o, onnx.TensorProto.UNDEFINED, None) for o in n.output],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)])
    return ReferenceEvaluator(m).run(None, feeds)


def _opset(model: onnx.ModelProto) -> int:
    return next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))


# ----------------------------------------------------------------------------------------------
# passes


def fold_constants(model: onnx.ModelProto) -> bool:
    """Evaluate constant subgraphs; fold Shape reads of static dimensions. Returns 'changed'."""
    g = model.graph
    changed = _inline_constant_nodes(g)
    shapes = _static_shapes(model)
    consts = _consts(g)
    outputs = _graph_outputs(g)
    producer = {o: n for n in g.node for o in n.output}
    opset = _opset(model)
    keep = []
    for n in g.node:
        if n.domain not in ("", "ai.onnx") or n.op_type in _NO_FOLD or any(o in outputs for o in n.output):
            keep.append(n)
            continue
        value = None
        if n.op_type == "Shape":
            dims = shapes.get(n.input[0])
            if dims is not None:
                attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
                sl = dims[slice(attrs.get("start", 0), attrs.get("end", None))]
                if all(d is not None for d in sl):
                    value = [np.array(sl, np.int64)]
        elif (n.op_type in ("Gather", "Slice") and n.input[0] in producer
              and producer[n.input[0]].op_type == "Shape" and all(i in consts for i in n.input[1:] if i)):
            # Reading only static entries of a partly symbolic shape.
            dims = shapes.get(producer[n.input[0]].input[0])
            sattrs = {a.name: helper.get_attribute_value(a) for a in producer[n.input[0]].attribute}
            if dims is not None:
                dims = dims[slice(sattrs.get("start", 0), sattrs.get("end", None))]
                marker = np.array([d if d is not None else -(10**15) for d in dims], np.int64)
                try:
                    out = _eval_node(n, [marker] + [consts[i] if i else None for i in n.input[1:]], opset)
                except Exception:  # noqa: BLE001 - an unevaluable node is simply kept
                    out = None
                if out is not None and np.all(out[0] > -(10**14)):
                    value = out
        elif all((i in consts) for i in n.input if i) and n.input:
            try:
                out = _eval_node(n, [consts[i] if i else None for i in n.input], opset)
            except Exception:  # noqa: BLE001
                out = None
            if out is not None and all(np.asarray(o).size <= _MAX_FOLD_ELEMENTS for o in out):
                value = out
        if value is None:
            keep.append(n)
            continue
        for name, v in zip(n.output, value):
            v = np.asarray(v)
            _set_initializer(g, name, v)
            consts[name] = v
        changed = True
    if changed:
        del g.node[:]
        g.node.extend(keep)
    return changed


def fold_batchnorm(model: onnx.ModelProto) -> bool:
    """Conv (constant weights) → BatchNormalization (inference, constant stats) → one Conv."""
    g = model.graph
    consts = _consts(g)
    users = _consumers(g)
    outputs = _graph_outputs(g)
    producer = {o: n for n in g.node for o in n.output}
    remove = set()
    changed = False
    for bn in g.node:
        if bn.op_type != "BatchNormalization" or len(bn.output) != 1:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in bn.attribute}
        if attrs.get("training_mode", 0):
            continue
        conv = producer.get(bn.input[0])
        if conv is None or conv.op_type != "Conv" or len(users[conv.output[0]]) != 1 or conv.output[0] in outputs:
            continue
        if not all(i in consts for i in list(conv.input[1:]) + list(bn.input[1:]) if i):
            continue
        w = consts[conv.input[1]].astype(np.float64)
        b = consts[conv.input[2]].astype(np.float64) if len(conv.input) > 2 and conv.input[2] else 0.0
        gamma, beta, mean, var = (consts[i].astype(np.float64) for i in bn.input[1:5])
        scale = gamma / np.sqrt(var + attrs.get("epsilon", 1e-5))
        w_new = (w * scale.reshape(-1, *([1] * (w.ndim - 1)))).astype(np.float32)
        b_new = ((b - mean) * scale + beta).astype(np.float32)
        w_name, b_name = _unique(g, conv.name + "_W_bnfold"), _unique(g, conv.name + "_B_bnfold")
        _set_initializer(g, w_name, w_new)
        _set_initializer(g, b_name, b_new)
        data = conv.input[0]
        del conv.input[:]
        conv.input.extend([data, w_name, b_name])
        # The fused Conv now writes what the BatchNormalization wrote.
        conv.output[0] = bn.output[0]
        remove.add(id(bn))
        changed = True
    if changed:
        keep = [n for n in g.node if id(n) not in remove]
        del g.node[:]
        g.node.extend(keep)
    return changed


def fuse_hardswish(model: onnx.ModelProto) -> bool:
    """x · clip(x + 3, 0, 6) · (1/6) (or / 6) → HardSwish(x).

    One op instead of four, and a unary one: Transposes then sink through it (they cannot pass
    the two-consumer ``x`` of the unfused form).
    """
    g = model.graph
    consts = _consts(g)
    users = _consumers(g)
    outputs = _graph_outputs(g)
    producer = {o: n for n in g.node for o in n.output}

    def const_is(name: str, value: float) -> bool:
        return name in consts and consts[name].size == 1 and abs(float(consts[name].reshape(())) - value) < 1e-6

    def single_use(name: str) -> bool:
        return len(users.get(name, [])) == 1 and name not in outputs

    remove: set[int] = set()
    new_nodes: list[tuple[int, onnx.NodeProto]] = []
    for k, last in enumerate(g.node):
        if last.op_type == "Mul" and len(last.input) == 2:
            scaled = next((i for i in last.input if not const_is(i, 1.0 / 6.0)), None)
            if scaled is None or not any(const_is(i, 1.0 / 6.0) for i in last.input):
                continue
        elif last.op_type == "Div" and const_is(last.input[1], 6.0):
            scaled = last.input[0]
        else:
            continue
        mul = producer.get(scaled)
        if mul is None or mul.op_type != "Mul" or not single_use(scaled) or id(mul) in remove:
            continue
        for a_idx in (0, 1):
            a, clip_out = mul.input[a_idx], mul.input[1 - a_idx]
            clip = producer.get(clip_out)
            if clip is None or clip.op_type != "Clip" or not single_use(clip_out) or len(clip.input) != 3:
                continue
            if not (const_is(clip.input[1], 0.0) and const_is(clip.input[2], 6.0)):
                continue
            add = producer.get(clip.input[0])
            if add is None or add.op_type != "Add" or not single_use(clip.input[0]):
                continue
            if not ((add.input[0] == a and const_is(add.input[1], 3.0))
                    or (add.input[1] == a and const_is(add.input[0], 3.0))):
                continue
            remove.update({id(last), id(mul), id(clip), id(add)})
            new_nodes.append((k, helper.make_node("HardSwish", [a], [last.output[0]],
                                                   name=_unique(g, mul.name + "_hardswish"))))
            break
    if not new_nodes:
        return False
    kept = []
    fused = dict(new_nodes)
    for k, n in enumerate(g.node):
        if k in fused:
            kept.append(fused[k])
        elif id(n) not in remove:
            kept.append(n)
    del g.node[:]
    g.node.extend(kept)
    toposort(g)
    return True


def fuse_layernorm(model: onnx.ModelProto) -> bool:
    """The decomposed layer norm jax2onnx writes for flax's LayerNorm → one LayerNormalization.

    Pattern (x normalised over its last axis, n = its size)::

        mean = ReduceSum(x) / n;  var = ReduceSumSquare(x − mean) / n      (mean, var broadcast
        y = (x − mean) · (1 / Sqrt(var + eps) · scale) + bias               back by Reshape/Expand)

    This is exactly LayerNormalization(axis=−1, epsilon=eps) (two-pass variance, as flax with
    ``use_fast_variance=False``); opset 17 has it and TensorRT ≥ 8.6 parses it.
    """
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    shapes = None
    vals: dict[str, np.ndarray] = {}

    def const(name: str) -> np.ndarray | None:
        if name not in inits:
            return None
        if name not in vals:
            vals[name] = numpy_helper.to_array(inits[name])
        return vals[name]

    def node(name: str, *ops: str) -> onnx.NodeProto | None:
        n = producer.get(name)
        return n if n is not None and n.op_type in ops else None

    def unbroadcast(name: str) -> str:
        n = producer.get(name)
        while n is not None and n.op_type in ("Expand", "Reshape", "Unsqueeze"):
            name = n.input[0]
            n = producer.get(name)
        return name

    def split(n: onnx.NodeProto):
        """(const input, other input) of a binary node, or None."""
        a, b = n.input[0], n.input[1]
        if const(b) is not None:
            return b, a
        if const(a) is not None:
            return a, b
        return None

    def mean_of(name: str, x: str, size: int) -> bool:
        d = node(unbroadcast(name), "Div")
        if d is None or const(d.input[1]) is None or const(d.input[1]).size != 1:
            return False
        r = node(d.input[0], "ReduceSum")
        return (r is not None and r.input[0] == x and float(const(d.input[1]).reshape(())) == size
                and len(r.input) > 1 and const(r.input[1]) is not None
                and [int(a) % rank for a in const(r.input[1]).ravel()] == [rank - 1])

    fused = 0
    for add in list(g.node):
        if add.op_type != "Add" or len(add.input) != 2:
            continue
        sp = split(add)
        if sp is None:
            continue
        bias_name, mul_out = sp
        m1 = node(mul_out, "Mul")
        if m1 is None:
            continue
        for k in (0, 1):
            centred, scaled = m1.input[k], m1.input[1 - k]
            s2, m2 = node(centred, "Sub"), node(scaled, "Mul")
            if s2 is None or m2 is None:
                continue
            sp2 = split(m2)
            if sp2 is None:
                continue
            scale_name, inv_out = sp2
            inv = node(inv_out, "Div", "Reciprocal")
            if inv is None:
                continue
            if inv.op_type == "Div":
                one = const(inv.input[0])
                if one is None or one.size != 1 or float(one.reshape(())) != 1.0:
                    continue
                sqrt = node(inv.input[1], "Sqrt")
            else:
                sqrt = node(inv.input[0], "Sqrt")
            a_eps = node(sqrt.input[0], "Add") if sqrt is not None else None
            if a_eps is None:
                continue
            sp3 = split(a_eps)
            if sp3 is None or const(sp3[0]).size != 1:
                continue
            eps = float(const(sp3[0]).reshape(()))
            x = s2.input[0]
            if shapes is None:
                shapes = _static_shapes(model)
            dims = shapes.get(x)
            if not dims or dims[-1] is None:
                continue
            rank, size = len(dims), dims[-1]
            scale, bias = const(scale_name), const(bias_name)
            if scale.size != size or bias.size != size:
                continue
            dv = node(unbroadcast(sp3[1]), "Div")
            rss = node(dv.input[0], "ReduceSumSquare") if dv is not None else None
            if rss is None or const(dv.input[1]) is None or float(const(dv.input[1]).reshape(())) != size:
                continue
            s1 = node(rss.input[0], "Sub")
            axes = [helper.get_attribute_value(a) for a in rss.attribute if a.name == "axes"]
            if (s1 is None or s1.input[0] != x or not axes or [int(a) % rank for a in axes[0]] != [rank - 1]
                    or not mean_of(s1.input[1], x, size) or not mean_of(s2.input[1], x, size)):
                continue
            sc = _unique(g, f"{add.output[0]}_ln_scale")
            bi = _unique(g, f"{add.output[0]}_ln_bias")
            g.initializer.extend([numpy_helper.from_array(scale.reshape(size).astype(np.float32), sc),
                                  numpy_helper.from_array(bias.reshape(size).astype(np.float32), bi)])
            ln = helper.make_node("LayerNormalization", [x, sc, bi], [add.output[0]], axis=-1, epsilon=eps,
                                  name=_unique(g, add.name + "_layernorm"))
            g.node.insert(list(g.node).index(add), ln)
            g.node.remove(add)
            fused += 1
            break
    return fused > 0


def _einsum_as_matmul(g: onnx.GraphProto, n: onnx.NodeProto, shapes, fresh) -> list[onnx.NodeProto] | None:
    """Transpose / Reshape / MatMul / Reshape / Transpose nodes computing Einsum ``n``, or None."""
    eq = helper.get_attribute_value(n.attribute[0])
    eq = (eq.decode() if isinstance(eq, bytes) else eq).replace(" ", "")
    if "..." in eq or "->" not in eq or len(n.input) != 2:
        return None
    lhs, rhs = eq.split("->")[0].split(",")
    out = eq.split("->")[1]
    if len(set(lhs)) != len(lhs) or len(set(rhs)) != len(rhs) or len(set(out)) != len(out):
        return None
    batch = [c for c in out if c in lhs and c in rhs]
    m_ax = [c for c in lhs if c in out and c not in rhs]
    n_ax = [c for c in rhs if c in out and c not in lhs]
    k_ax = [c for c in lhs if c in rhs and c not in out]
    if set(lhs) != set(batch + m_ax + k_ax) or set(rhs) != set(batch + k_ax + n_ax) or set(out) != set(batch + m_ax + n_ax):
        return None  # letters summed in one operand only
    da, db = shapes.get(n.input[0]), shapes.get(n.input[1])
    if da is None or db is None or len(da) != len(lhs) or len(db) != len(rhs):
        return None
    size = {c: da[lhs.index(c)] for c in lhs}
    size.update({c: db[rhs.index(c)] for c in rhs if size.get(c) is None})
    # Tokens times a weight matrix ("abcd,de->abce"): MatMul broadcasts the left operand's leading
    # axes itself, so they may be symbolic (a dynamic batch) and need no Reshape.
    broadcast = not batch and len(k_ax) == 1 and len(n_ax) == 1 and size[k_ax[0]] is not None
    if not broadcast and any(size[c] is None for c in m_ax + k_ax + n_ax):
        return None
    nodes: list[onnx.NodeProto] = []

    def transpose(name: str, src: str, order: str) -> str:
        perm = [src.index(c) for c in order]
        if perm == list(range(len(perm))):
            return name
        o = fresh(n.output[0] + "_t")
        nodes.append(helper.make_node("Transpose", [name], [o], perm=perm))
        return o

    def reshape(name: str, dims: list[int]) -> str:
        o, s = fresh(n.output[0] + "_r"), fresh(n.output[0] + "_shape")
        g.initializer.append(numpy_helper.from_array(np.array(dims, np.int64), s))
        nodes.append(helper.make_node("Reshape", [name, s], [o]))
        return o

    def prod(axes) -> int:
        return int(np.prod([size[c] for c in axes])) if axes else 1

    a = transpose(n.input[0], lhs, "".join(batch + m_ax + k_ax))
    b = transpose(n.input[1], rhs, "".join(batch + k_ax + n_ax))
    keep = [0] * len(batch)  # Reshape's 0 copies a (possibly symbolic) batch dim
    if not broadcast and (len(m_ax) != 1 or len(k_ax) != 1):
        a = reshape(a, keep + [prod(m_ax), prod(k_ax)])
    if len(k_ax) != 1 or len(n_ax) != 1:
        b = reshape(b, keep + [prod(k_ax), prod(n_ax)])
    mm = fresh(n.output[0] + "_mm")
    nodes.append(helper.make_node("MatMul", [a, b], [mm]))
    res = mm
    if not broadcast and (len(m_ax) != 1 or len(n_ax) != 1):
        res = reshape(mm, keep + [size[c] for c in m_ax + n_ax])
    order = "".join(batch + m_ax + n_ax)
    perm = [order.index(c) for c in out]
    if perm == list(range(len(perm))):
        nodes.append(helper.make_node("Identity", [res], [n.output[0]]))
    else:
        nodes.append(helper.make_node("Transpose", [res], [n.output[0]], perm=perm))
    return nodes


def einsum_to_matmul(model: onnx.ModelProto) -> bool:
    """Einsum (no ellipsis, static non-batch dims) → Transpose + MatMul (+ Reshape): what every
    runtime has a fast kernel for (ONNX Runtime's Einsum is slow; TensorRT restricts it)."""
    g = model.graph
    if not any(n.op_type == "Einsum" for n in g.node):
        return False
    shapes = _static_shapes(model)
    taken = {o for n in g.node for o in n.output} | {t.name for t in g.initializer}

    def fresh(base: str) -> str:
        k, name = 0, base
        while name in taken:
            k += 1
            name = f"{base}_{k}"
        taken.add(name)
        return name

    out_nodes, changed = [], False
    for n in g.node:
        rep = _einsum_as_matmul(g, n, shapes, fresh) if n.op_type == "Einsum" else None
        if rep is None:
            out_nodes.append(n)
        else:
            out_nodes.extend(rep)
            changed = True
    if changed:
        del g.node[:]
        g.node.extend(out_nodes)
    return changed


def expand_channel_multiplier(model: onnx.ModelProto) -> bool:
    """Depthwise Conv with a channel multiplier m (group = C_in, C_out = m·C_in) → Gather that
    repeats each input channel m times + a depthwise Conv with group = C_out (multiplier 1).

    Exact (output channel o reads input o // m either way). ONNX Runtime has a fast (NCHWc)
    kernel only for multiplier 1; its generic grouped path runs the multiplier-2 convs of the SCE
    blocks at a few GFLOP/s.
    """
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    out_nodes, changed = [], False
    taken = {o for n in g.node for o in n.output} | set(inits)
    for n in g.node:
        if n.op_type == "Conv" and n.input[1] in inits:
            group = next((a.i for a in n.attribute if a.name == "group"), 1)
            w = inits[n.input[1]].dims
            if group > 1 and w[1] == 1 and w[0] > group and w[0] % group == 0:
                mult = w[0] // group
                idx_name, rep = f"{n.name or n.output[0]}_repeat_idx", f"{n.output[0]}_repeated"
                while idx_name in taken or rep in taken:
                    idx_name, rep = idx_name + "_", rep + "_"
                taken |= {idx_name, rep}
                g.initializer.append(numpy_helper.from_array(np.repeat(np.arange(group, dtype=np.int64), mult), idx_name))
                out_nodes.append(helper.make_node("Gather", [n.input[0], idx_name], [rep], axis=1))
                n.input[0] = rep
                for a in n.attribute:
                    if a.name == "group":
                        a.i = w[0]
                changed = True
        out_nodes.append(n)
    if changed:
        del g.node[:]
        g.node.extend(out_nodes)
    return changed


def canonical_gelu(model: onnx.ModelProto) -> bool:
    """jax's exact GELU, 0.5·x · (1 + erf(x · 0.7071…)), rewritten in the form PyTorch exports,
    x · (1 + erf(x / 1.4142…)) · 0.5: the pattern ONNX Runtime (and TensorRT) fuse into one GELU
    kernel. Equal up to float rounding (one ulp in the scaled argument)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    users = _consumers(g)
    outputs = _graph_outputs(g)

    def scalar(name: str) -> float | None:
        t = inits.get(name)
        if t is None:
            return None
        v = numpy_helper.to_array(t)
        return float(v.reshape(())) if v.size == 1 else None

    def split(n):
        for k in (0, 1):
            v = scalar(n.input[k])
            if v is not None:
                return v, n.input[1 - k]
        return None, None

    taken = {o for n in g.node for o in n.output} | set(inits)

    def fresh(base: str) -> str:
        k, name = 0, base
        while name in taken:
            k += 1
            name = f"{base}_{k}"
        taken.add(name)
        return name

    consts = {}

    def const(value: float) -> str:
        if value not in consts:
            consts[value] = fresh(f"gelu_const_{value:g}".replace(".", "_"))
            g.initializer.append(numpy_helper.from_array(np.array(value, np.float32), consts[value]))
        return consts[value]

    new_nodes: dict[int, list[onnx.NodeProto]] = {}
    for k, last in enumerate(g.node):
        if last.op_type != "Mul":
            continue
        for j in (0, 1):
            h, pl = producer.get(last.input[j]), producer.get(last.input[1 - j])
            if h is None or pl is None or h.op_type != "Mul" or pl.op_type != "Add":
                continue
            half, x = split(h)
            one, erf_out = split(pl)
            erf = producer.get(erf_out) if erf_out else None
            if half != 0.5 or one != 1.0 or erf is None or erf.op_type != "Erf":
                continue
            sc = producer.get(erf.input[0])
            if sc is None or sc.op_type != "Mul":
                continue
            c, x2 = split(sc)
            if c is None or abs(c - 0.7071067811865476) > 1e-6 or x2 != x:
                continue
            if any(len(users[o]) != 1 or o in outputs for o in (h.output[0], pl.output[0], erf_out, sc.output[0])):
                continue
            a, e, p1, q = (fresh(f"{last.output[0]}_gelu_{s}") for s in ("div", "erf", "add", "mul"))
            new_nodes[k] = [
                helper.make_node("Div", [x, const(1.4142135623730951)], [a]),
                helper.make_node("Erf", [a], [e]),
                helper.make_node("Add", [e, const(1.0)], [p1]),
                helper.make_node("Mul", [x, p1], [q]),
                helper.make_node("Mul", [q, const(0.5)], [last.output[0]]),
            ]
            break
    if not new_nodes:
        return False
    out = []
    for k, n in enumerate(g.node):
        out.extend(new_nodes.get(k, [n]))
    del g.node[:]
    g.node.extend(out)
    return True


# ----------------------------------------------------------------------------------------------
# region rewrites, checked numerically: a subgraph of layout / elementwise ops that computes
# what one standard op computes (2x bilinear upsampling, reflection padding) becomes that op.

_UPSAMPLE_OPS = {"Slice", "Concat", "Gather", "Mul", "Add", "Unsqueeze", "Reshape"}
_PAD_OPS = {"Slice", "Concat", "Gather"}


def _collect_region(name, allowed, producer, inits, max_nodes=64):
    """Nodes (topological order) computing ``name`` from one non-constant leaf, or None."""
    nodes, leaves, seen, stack = {}, set(), set(), [name]
    while stack:
        v = stack.pop()
        if v in seen or v in inits or not v:
            continue
        seen.add(v)
        n = producer.get(v)
        if n is None or n.op_type not in allowed or n.domain not in ("", "ai.onnx"):
            leaves.add(v)
            continue
        nodes[id(n)] = n
        if len(nodes) > max_nodes:
            return None
        stack.extend(n.input)
    if len(leaves) != 1:
        return None
    return nodes, leaves.pop()


def _run_region(nodes, leaf, x, out_name, inits, opset):
    from onnx.reference import ReferenceEvaluator

    used = {i for n in nodes for i in n.input if i in inits}
    g = helper.make_graph(
        [n for n in nodes], "region",
        [helper.make_tensor_value_info(leaf, onnx.TensorProto.FLOAT, x.shape)],
        [helper.make_tensor_value_info(out_name, onnx.TensorProto.FLOAT, None)],
        [inits[i] for i in used])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)])
    return ReferenceEvaluator(m).run(None, {leaf: x})[0]


def _upsample2x_reference(x: np.ndarray, axis: int) -> np.ndarray:
    """2x linear upsampling along ``axis``, half-pixel centres, edges clamped (PyTorch bilinear
    with align_corners=False, one axis)."""
    n = x.shape[axis]
    idx = np.arange(n)
    prev = np.take(x, np.maximum(idx - 1, 0), axis=axis)
    nxt = np.take(x, np.minimum(idx + 1, n - 1), axis=axis)
    even = 0.25 * prev + 0.75 * x
    odd = 0.75 * x + 0.25 * nxt
    out = np.stack([even, odd], axis=axis + 1)
    shape = list(x.shape)
    shape[axis] = 2 * n
    return out.reshape(shape)


def _ort_single(node: onnx.NodeProto, inits: dict, x: np.ndarray, opset: int) -> np.ndarray:
    import onnxruntime as ort

    used = [inits[i] for i in node.input if i in inits]
    g = helper.make_graph([node], "one", [helper.make_tensor_value_info(node.input[0], onnx.TensorProto.FLOAT, x.shape)],
                          [helper.make_tensor_value_info(node.output[0], onnx.TensorProto.FLOAT, None)], used)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)])
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, {node.input[0]: x})[0]


def fuse_resize_and_pad(model: onnx.ModelProto) -> bool:
    """Replace subgraphs that compute a 2x bilinear upsampling along one axis by ``Resize``
    (linear, half_pixel) and subgraphs that compute a reflection padding by ``Pad`` (reflect).

    jax2onnx writes the model's static-index upsampling (slices, weighted sums, stack) and
    ``jnp.pad(mode="reflect")`` (slices, reversals, concats) literally: dozens of ops on the
    largest tensors of the decoder. A candidate region is accepted only if running it (ONNX
    reference evaluator, on random data of its real shape) equals the numpy definition and the
    replacement op run by ONNX Runtime equals it too (to 1e-6).
    """
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    users = _consumers(g)
    outputs = _graph_outputs(g)
    shapes = _static_shapes(model)
    opset = _opset(model)
    rng = np.random.default_rng(0)
    replaced: dict[int, onnx.NodeProto] = {}
    dead: set[int] = set()
    taken = {o for n in g.node for o in n.output} | set(inits)

    def fresh(base: str) -> str:
        k, name = 0, base
        while name in taken:
            k += 1
            name = f"{base}_{k}"
        taken.add(name)
        return name

    for anchor in list(g.node)[::-1]:  # from the graph's end: the largest region first
        if id(anchor) in dead or anchor.op_type not in ("Reshape", "Concat") or len(anchor.output) != 1:
            continue
        out = anchor.output[0]
        out_shape = shapes.get(out)
        allowed = _UPSAMPLE_OPS if anchor.op_type == "Reshape" else _PAD_OPS
        region = _collect_region(out, allowed, producer, inits)
        if region is None or out_shape is None:
            continue
        nodes_by_id, leaf = region
        in_shape = shapes.get(leaf)
        if in_shape is None or len(in_shape) != len(out_shape):
            continue
        # A symbolic dimension (the batch) must be one in both and is checked at size 2.
        if any((a is None) != (b is None) for a, b in zip(in_shape, out_shape)):
            continue
        in_shape = [2 if d is None else d for d in in_shape]
        out_shape = [2 if d is None else d for d in out_shape]
        if any(id(n) in dead for n in nodes_by_id.values()):
            continue
        # Every intermediate value must stay inside the region.
        inside = {id(n) for n in nodes_by_id.values()}
        if any(o != out and (o in outputs or any(id(u) not in inside for u in users.get(o, [])))
               for n in nodes_by_id.values() for o in n.output):
            continue
        grow = [o - i for o, i in zip(out_shape, in_shape)]
        order = [n for n in g.node if id(n) in inside]
        x = rng.standard_normal(in_shape).astype(np.float32)
        if anchor.op_type == "Reshape" and sum(1 for d in grow if d) == 1:
            axis = next(k for k, d in enumerate(grow) if d)
            if out_shape[axis] != 2 * in_shape[axis]:
                continue
            ref = _upsample2x_reference(x, axis)
            scales = np.ones(len(in_shape), np.float32)
            scales[axis] = 2.0
            sc = fresh(out + "_scales")
            new = helper.make_node("Resize", [leaf, "", sc], [out], mode="linear",
                                   coordinate_transformation_mode="half_pixel", name=fresh(out + "_resize"))
            extra = {sc: numpy_helper.from_array(scales, sc)}
        elif anchor.op_type == "Concat" and any(grow) and all(d >= 0 and d % 2 == 0 for d in grow) and len(order) > 1:
            half = [d // 2 for d in grow]
            if any(h >= s for h, s in zip(half, in_shape)):
                continue
            ref = np.pad(x, [(h, h) for h in half], mode="reflect")
            pads = fresh(out + "_pads")
            new = helper.make_node("Pad", [leaf, pads], [out], mode="reflect", name=fresh(out + "_pad"))
            extra = {pads: numpy_helper.from_array(np.array(half + half, np.int64), pads)}
        else:
            continue
        try:
            got = _run_region(order, leaf, x, out, inits, opset)
            via_op = _ort_single(new, {**inits, **extra}, x, opset)
        except Exception:  # noqa: BLE001 - a region the evaluators cannot run is left alone
            continue
        tol = 1e-6 * max(1.0, float(np.abs(ref).max()))
        if got.shape != ref.shape or np.abs(got - ref).max() > tol or np.abs(via_op - ref).max() > tol:
            continue
        g.initializer.extend(extra.values())
        inits.update(extra)
        replaced[id(anchor)] = new
        dead |= inside - {id(anchor)}
    if not replaced:
        return False
    keep = []
    for n in g.node:
        if id(n) in replaced:
            keep.append(replaced[id(n)])
        elif id(n) not in dead:
            keep.append(n)
    del g.node[:]
    g.node.extend(keep)
    toposort(g)
    return True


def merge_resizes(model: onnx.ModelProto) -> bool:
    """Resize(linear, half_pixel) along one axis followed by one along another → a single Resize
    (separable bilinear interpolation is the same as 2-D bilinear)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    users = _consumers(g)
    outputs = _graph_outputs(g)

    def key(n):
        a = {x.name: helper.get_attribute_value(x) for x in n.attribute}
        return a.get("mode"), a.get("coordinate_transformation_mode")

    changed = False
    for n2 in list(g.node):
        if n2.op_type != "Resize" or len(n2.input) < 3 or n2.input[2] not in inits:
            continue
        n1 = producer.get(n2.input[0])
        if (n1 is None or n1.op_type != "Resize" or n1 not in g.node or len(n1.input) < 3 or n1.input[2] not in inits
                or len(users[n1.output[0]]) != 1 or n1.output[0] in outputs or key(n1) != key(n2)
                or key(n1) != (b"linear", b"half_pixel")):
            continue
        s1, s2 = numpy_helper.to_array(inits[n1.input[2]]), numpy_helper.to_array(inits[n2.input[2]])
        if np.any((s1 != 1) & (s2 != 1)):
            continue
        name = _unique(g, n2.output[0] + "_scales2d")
        g.initializer.append(numpy_helper.from_array((s1 * s2).astype(np.float32), name))
        inits[name] = g.initializer[-1]
        n2.input[0], n2.input[2] = n1.input[0], name
        g.node.remove(n1)
        changed = True
    return changed


def collapse_split_transpose_merge(model: onnx.ModelProto) -> bool:
    """Reshape (split one axis into consecutive ones) → Transpose (keeps them together, in order)
    → Reshape (merges them again) is one Transpose of the unsplit tensor.

    The 5-D token layout (B, h, w, heads, ch) of the attention, flattened again by the Einsum →
    MatMul rewrite, leaves such chains; collapsing them lets ``softmax_last_axis`` see the
    Softmax and the Transpose next to each other."""
    g = model.graph
    producer = {o: n for n in g.node for o in n.output}
    users = _consumers(g)
    outputs = _graph_outputs(g)
    shapes = None
    changed = False
    for r2 in list(g.node):
        if r2.op_type != "Reshape":
            continue
        t = producer.get(r2.input[0])
        if t is None or t.op_type != "Transpose" or len(users[t.output[0]]) != 1 or t.output[0] in outputs:
            continue
        r1 = producer.get(t.input[0])
        if r1 is None or r1.op_type != "Reshape" or len(users[r1.output[0]]) != 1 or r1.output[0] in outputs:
            continue
        if shapes is None:
            shapes = _static_shapes(model)
        src, mid, dst = shapes.get(r1.input[0]), shapes.get(r1.output[0]), shapes.get(r2.output[0])
        if src is None or mid is None or dst is None or len(mid) <= len(src):
            continue
        k = len(mid) - len(src) + 1  # axis i of src becomes mid[i:i+k]
        split = next((i for i in range(len(src)) if mid[:i] == src[:i] and mid[i + k:] == src[i + 1:]), None)
        if split is None or any(d is None for d in mid[split:split + k]) or src[split] is None:
            continue
        if int(np.prod(mid[split:split + k])) != src[split]:
            continue
        perm = list(helper.get_attribute_value(t.attribute[0]))
        group = list(range(split, split + k))
        pos = [perm.index(a) for a in group]
        if pos != list(range(pos[0], pos[0] + k)):
            continue
        t_out = [mid[a] for a in perm]
        merged = t_out[:pos[0]] + [src[split]] + t_out[pos[0] + k:]
        if len(dst) != len(merged) or any(a is not None and b is not None and a != b for a, b in zip(dst, merged)) \
                or any(a is None and b is not None for a, b in zip(dst, merged)):
            continue
        units = [a for a in perm if a not in group[1:]]  # mid axes in output order, group as one
        new_perm = [a if a <= split else a - (k - 1) for a in units]
        t.input[0] = r1.input[0]
        del t.attribute[:]
        t.attribute.append(helper.make_attribute("perm", new_perm))
        t.output[0] = r2.output[0]
        g.node.remove(r2)
        changed = True
    return changed


def softmax_last_axis(model: onnx.ModelProto) -> bool:
    """Softmax over a non-last axis whose only consumer is a Transpose → Transpose first, then a
    Softmax over the axis it moved (exact). ONNX Runtime's Softmax is fast on the last axis and
    transposes internally otherwise."""
    g = model.graph
    users = _consumers(g)
    outputs = _graph_outputs(g)
    changed = False
    for sm in list(g.node):
        if sm.op_type != "Softmax" or sm.output[0] in outputs:
            continue
        cons = users.get(sm.output[0], [])
        if len(cons) != 1 or cons[0].op_type != "Transpose":
            continue
        t = cons[0]
        perm = list(helper.get_attribute_value(t.attribute[0]))
        axis = next((a.i for a in sm.attribute if a.name == "axis"), -1) % len(perm)
        new_axis = perm.index(axis)
        if new_axis != len(perm) - 1:
            continue
        x, mid, out = sm.input[0], sm.output[0], t.output[0]
        t.input[0], t.output[0] = x, mid
        sm.input[0], sm.output[0] = mid, out
        del sm.attribute[:]
        sm.attribute.append(helper.make_attribute("axis", new_axis))
        changed = True
    if changed:
        toposort(g)
    return changed


def merge_pads(model: onnx.ModelProto) -> bool:
    """Pad(reflect) of some axes followed by Pad(reflect) of other axes → one Pad (reflection
    padding is separable: padding H then W equals padding both at once, corners included)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    users = _consumers(g)
    outputs = _graph_outputs(g)

    def mode(n):
        m = next((helper.get_attribute_value(a) for a in n.attribute if a.name == "mode"), b"constant")
        return m.decode() if isinstance(m, bytes) else m

    changed = False
    for p2 in list(g.node):
        if p2.op_type != "Pad" or mode(p2) != "reflect" or len(p2.input) > 2 or p2.input[1] not in inits:
            continue
        p1 = producer.get(p2.input[0])
        if (p1 is None or p1 not in g.node or p1.op_type != "Pad" or mode(p1) != "reflect" or len(p1.input) > 2
                or p1.input[1] not in inits or len(users[p1.output[0]]) != 1 or p1.output[0] in outputs):
            continue
        a, b = numpy_helper.to_array(inits[p1.input[1]]), numpy_helper.to_array(inits[p2.input[1]])
        r = len(a) // 2
        used1 = (a[:r] != 0) | (a[r:] != 0)
        used2 = (b[:r] != 0) | (b[r:] != 0)
        if np.any(used1 & used2):
            continue
        name = _unique(g, p2.output[0] + "_pads")
        g.initializer.append(numpy_helper.from_array((a + b).astype(np.int64), name))
        inits[name] = g.initializer[-1]
        p2.input[0], p2.input[1] = p1.input[0], name
        g.node.remove(p1)
        changed = True
    return changed


def _inverse_perm(p: list[int]) -> list[int]:
    inv = [0] * len(p)
    for k, v in enumerate(p):
        inv[v] = k
    return inv


def sink_transposes(model: onnx.ModelProto) -> bool:
    """Push Transposes down through elementwise ops and Concat; cancel inverse pairs.

    Sweeps the graph, rewriting every pattern whose nodes no earlier rewrite of the same sweep
    touched, until a sweep finds nothing.
    """
    g = model.graph
    changed_any = False
    taken = {o for n in g.node for o in n.output} | {t.name for t in g.initializer} | {i.name for i in g.input}

    def fresh(base: str) -> str:
        k, name = 0, base
        while name in taken:
            k += 1
            name = f"{base}_{k}"
        taken.add(name)
        return name

    def perm_of(n: onnx.NodeProto) -> list[int]:
        return list(helper.get_attribute_value(n.attribute[0]))

    while True:
        changed = False
        inits = {t.name: t for t in g.initializer}
        users = _consumers(g)
        outputs = _graph_outputs(g)
        producer = {o: n for n in g.node for o in n.output}
        dirty: set[int] = set()
        removed: set[int] = set()

        def clean(*nodes) -> bool:
            return all(id(n) not in dirty for n in nodes)

        for t in list(g.node):
            if t.op_type != "Transpose" or id(t) in dirty or id(t) in removed or t.output[0] in outputs:
                continue
            perm = perm_of(t)
            x, out = t.input[0], t.output[0]
            cons = users.get(out, [])
            if not cons or not clean(*cons):
                continue
            # Transpose → Transpose: compose (and drop when the result is the identity).
            t2 = next((c for c in cons if c.op_type == "Transpose"), None)
            if t2 is not None:
                r = [perm[k] for k in perm_of(t2)]
                if r == list(range(len(r))) and t2.output[0] in outputs:
                    # A graph output keeps its name: an Identity, folded by eliminate_dead.
                    t2.op_type = "Identity"
                    t2.input[0] = x
                    del t2.attribute[:]
                elif r == list(range(len(r))):
                    for u in users.get(t2.output[0], []):
                        for k, i in enumerate(u.input):
                            if i == t2.output[0]:
                                u.input[k] = x
                        dirty.add(id(u))
                    removed.add(id(t2))
                else:
                    t2.input[0] = x
                    del t2.attribute[:]
                    t2.attribute.append(helper.make_attribute("perm", r))
                dirty.update({id(t), id(t2)})
                changed = True
                continue
            if len(cons) != 1:
                continue
            c = cons[0]
            if c.op_type in _UNARY_ELEMENTWISE and c.input[0] == out and len(c.output) == 1:
                tmp = fresh(c.output[0] + "_pre_transpose")
                c.input[0], final = x, c.output[0]
                c.output[0] = tmp
                t.input[0], t.output[0] = tmp, final
                dirty.update({id(t), id(c)})
                changed = True
                continue
            if (c.op_type in ("Resize", "Pad") and c.input[0] == out and len(c.output) == 1
                    and len(c.input) > (2 if c.op_type == "Resize" else 1)):
                k_in = 2 if c.op_type == "Resize" else 1
                if c.input[k_in] not in inits or (c.op_type == "Resize" and c.input[1]) or \
                        (c.op_type == "Pad" and len(c.input) > 3 and c.input[3]):
                    continue
                v = numpy_helper.to_array(inits[c.input[k_in]])
                inv = _inverse_perm(perm)
                if c.op_type == "Resize":
                    v2 = v[inv]
                else:
                    r = len(perm)
                    v2 = np.concatenate([v[:r][inv], v[r:][inv]])
                name = fresh(c.input[k_in] + "_t")
                g.initializer.append(numpy_helper.from_array(np.ascontiguousarray(v2), name))
                inits[name] = g.initializer[-1]
                tmp = fresh(c.output[0] + "_pre_transpose")
                c.input[0], c.input[k_in] = x, name
                final = c.output[0]
                c.output[0] = tmp
                t.input[0], t.output[0] = tmp, final
                dirty.update({id(t), id(c)})
                changed = True
                continue
            if c.op_type in _BINARY_ELEMENTWISE and len(c.input) == 2 and len(c.output) == 1:
                k = list(c.input).index(out)
                other = c.input[1 - k]
                new_other, pt = None, None
                if other == out:
                    new_other = x
                elif other in inits:
                    v = numpy_helper.to_array(inits[other])
                    if v.ndim <= len(perm):
                        v = v.reshape((1,) * (len(perm) - v.ndim) + v.shape)
                        new_other = fresh(other + "_t")
                        g.initializer.append(numpy_helper.from_array(
                            np.ascontiguousarray(v.transpose(_inverse_perm(perm))), new_other))
                else:
                    pt = producer.get(other)
                    if (pt is not None and pt.op_type == "Transpose" and clean(pt) and id(pt) not in removed
                            and len(users[other]) == 1 and perm_of(pt) == perm and other not in outputs):
                        new_other = pt.input[0]
                    else:
                        pt = None
                if new_other is None:
                    continue
                tmp = fresh(c.output[0] + "_pre_transpose")
                c.input[k], c.input[1 - k] = x, new_other
                final = c.output[0]
                c.output[0] = tmp
                t.input[0], t.output[0] = tmp, final
                if pt is not None:
                    removed.add(id(pt))
                dirty.update({id(t), id(c)})
                changed = True
                continue
            if c.op_type == "Concat" and len(c.output) == 1:
                srcs = []
                for i in c.input:
                    pt = producer.get(i)
                    if (pt is None or pt.op_type != "Transpose" or len(users[i]) != 1 or i in outputs
                            or perm_of(pt) != perm or not (pt is t or clean(pt)) or id(pt) in removed):
                        srcs = None
                        break
                    srcs.append(pt)
                if not srcs:
                    continue
                axis = helper.get_attribute_value(c.attribute[0]) % len(perm)
                for k, pt in enumerate(srcs):
                    c.input[k] = pt.input[0]
                    if pt is not t:
                        removed.add(id(pt))
                del c.attribute[:]
                c.attribute.append(helper.make_attribute("axis", perm[axis]))
                tmp = fresh(c.output[0] + "_pre_transpose")
                final = c.output[0]
                c.output[0] = tmp
                t.input[0], t.output[0] = tmp, final
                dirty.update({id(t), id(c)} | {id(pt) for pt in srcs})
                changed = True
        if not changed:
            break
        if removed:
            keep = [n for n in g.node if id(n) not in removed]
            del g.node[:]
            g.node.extend(keep)
        toposort(g)
        changed_any = True
    return changed_any


def explicit_conv_pads(model: onnx.ModelProto) -> bool:
    """Replace Conv ``auto_pad`` (SAME_UPPER / SAME_LOWER / VALID) by explicit ``pads``."""
    g = model.graph
    shapes = None
    consts = _consts(g)
    changed = False
    for n in g.node:
        if n.op_type != "Conv":
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        mode = attrs.get("auto_pad", b"NOTSET")
        mode = mode.decode() if isinstance(mode, bytes) else mode
        if mode == "NOTSET" or n.input[1] not in consts:
            continue
        kernel = consts[n.input[1]].shape[2:]
        nd = len(kernel)
        strides = attrs.get("strides", [1] * nd)
        dil = attrs.get("dilations", [1] * nd)
        if mode == "VALID":
            pads = [0] * (2 * nd)
        else:
            if shapes is None:
                shapes = _static_shapes(model)
            dims = shapes.get(n.input[0])
            if dims is None or any(d is None for d in dims[2:]):
                continue
            begin, end = [], []
            for d_in, k, s, d in zip(dims[2:], kernel, strides, dil):
                out = -(-d_in // s)
                total = max((out - 1) * s + (k - 1) * d + 1 - d_in, 0)
                lo = total // 2 if mode == "SAME_UPPER" else total - total // 2
                begin.append(lo)
                end.append(total - lo)
            pads = begin + end
        keep = [a for a in n.attribute if a.name not in ("auto_pad", "pads")]
        del n.attribute[:]
        n.attribute.extend(keep)
        n.attribute.append(helper.make_attribute("pads", pads))
        changed = True
    return changed


def eliminate_dead(model: onnx.ModelProto) -> bool:
    """Bypass Identity nodes; drop nodes and initializers that no graph output depends on."""
    g = model.graph
    outputs = _graph_outputs(g)
    changed = False
    users = _consumers(g)
    producer = {o: n for n in g.node for o in n.output}
    inputs = {i.name for i in g.input}
    for n in list(g.node):
        if n.op_type != "Identity":
            continue
        src, dst = n.input[0], n.output[0]
        if dst not in outputs:
            _rename_input(g, dst, src)
            g.node.remove(n)
            changed = True
        elif src in producer and src not in outputs and src not in inputs and len(users[src]) == 1:
            # The producer writes the graph output directly.
            p = producer[src]
            p.output[list(p.output).index(src)] = dst
            g.node.remove(n)
            changed = True
    producer = {o: n for n in g.node for o in n.output}
    live_nodes: set[int] = set()
    stack = list(outputs)
    seen: set[str] = set()
    while stack:
        name = stack.pop()
        if name in seen:
            continue
        seen.add(name)
        n = producer.get(name)
        if n is not None and id(n) not in live_nodes:
            live_nodes.add(id(n))
            stack.extend(i for i in n.input if i)
    keep = [n for n in g.node if id(n) in live_nodes]
    if len(keep) != len(g.node):
        del g.node[:]
        g.node.extend(keep)
        changed = True
    inits = [t for t in g.initializer if t.name in seen]
    if len(inits) != len(g.initializer):
        del g.initializer[:]
        g.initializer.extend(inits)
        changed = True
    return changed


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
    consts = _consts(g)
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
        const = _unique(g, name + "_static")
        _set_initializer(g, const, np.asarray(value))
        n.input[k] = const
        changed = True
    return changed


def _fixed_point(out: onnx.ModelProto, max_rounds: int) -> None:
    for _ in range(max_rounds):
        changed = fold_constants(out)
        changed |= fuse_hardswish(out)
        changed |= fuse_layernorm(out)
        changed |= fuse_resize_and_pad(out)
        changed |= merge_resizes(out)
        changed |= merge_pads(out)
        changed |= einsum_to_matmul(out)
        changed |= collapse_split_transpose_merge(out)
        changed |= softmax_last_axis(out)
        changed |= fold_batchnorm(out)
        changed |= sink_transposes(out)
        changed |= eliminate_dead(out)
        if not changed:
            break


def name_nodes(graph: onnx.GraphProto) -> None:
    """Give every unnamed node a unique name (``<op>_<k>``): profiles, TensorRT's layer names and
    ``onnxruntime.quantization``'s ``nodes_to_exclude`` address nodes by name, and the passes above
    create nodes without one."""
    taken = {n.name for n in graph.node if n.name}
    k = 0
    for n in graph.node:
        if n.name:
            continue
        while f"{n.op_type}_{k}" in taken:
            k += 1
        n.name = f"{n.op_type}_{k}"
        taken.add(n.name)
        k += 1


def optimize(model: onnx.ModelProto, max_rounds: int = 20, *, expand_multiplier: bool = True) -> onnx.ModelProto:
    """All passes above to a fixed point, on a copy; value_info is re-inferred at the end."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    # jax2onnx's value_info and even its declared output shapes can be stale (it cancels layout
    # Transposes after recording NHWC shapes), so shapes are re-inferred from the graph itself.
    del out.graph.value_info[:]
    for o in out.graph.output:
        o.type.tensor_type.ClearField("shape")
    _fixed_point(out, max_rounds)
    if resolve_batch_shapes(out):
        _fixed_point(out, max_rounds)
    explicit_conv_pads(out)
    if expand_multiplier:
        expand_channel_multiplier(out)
    canonical_gelu(out)
    eliminate_dead(out)
    toposort(out.graph)
    name_nodes(out.graph)
    # Domains the graph does not use are noise (and unknown ones trouble some parsers).
    used = {n.domain for n in out.graph.node} | {""}
    keep = [o for o in out.opset_import if o.domain in used or o.domain == "ai.onnx"]
    del out.opset_import[:]
    out.opset_import.extend(keep)
    del out.graph.value_info[:]
    return onnx.shape_inference.infer_shapes(out, strict_mode=True, data_prop=True)
