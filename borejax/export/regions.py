"""Region rewrites, checked numerically: a subgraph of layout / elementwise ops that computes what
one standard op computes (2x bilinear upsampling, reflection padding) becomes that op.

jax2onnx writes DepthNet's static-index upsampling and ``jnp.pad(mode="reflect")`` literally:
dozens of ops on the decoder's largest tensors, which neither ONNX Runtime nor TensorRT merges.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper

from borejax.export import _graph as gu

_UPSAMPLE_OPS = {"Slice", "Concat", "Gather", "Mul", "Add", "Unsqueeze", "Reshape", "Transpose"}


# Transpose: ONNX Runtime leaves Transposes inside the regions (around the one-column reversals).
_PAD_OPS = {"Slice", "Concat", "Gather", "Transpose"}


def _collect_region(name, allowed, producer, inits, stop=frozenset(), max_nodes=64):
    """(nodes by id, leaves): the ops of ``allowed`` computing ``name``, back to non-constant
    values made otherwise (or in ``stop``); None past ``max_nodes``."""
    nodes, leaves, seen, stack = {}, set(), set(), [name]
    while stack:
        v = stack.pop()
        if v in seen or v in inits or not v:
            continue
        seen.add(v)
        n = producer.get(v)
        if v in stop or n is None or n.op_type not in allowed or n.domain not in ("", "ai.onnx"):
            leaves.add(v)
            continue
        nodes[id(n)] = n
        if len(nodes) > max_nodes:
            return None
        stack.extend(n.input)
    return nodes, leaves


def _candidate_regions(name, allowed, producer, inits):
    """(nodes by id, leaf) pairs that compute ``name`` from one non-constant value: the whole
    region of ``allowed`` ops, then the region cut at the data input of each of its Slices, the
    earliest first (ONNX Runtime's Transposes around it, or a Concat it pads, lie beyond)."""
    region = _collect_region(name, allowed, producer, inits)
    if region is None:
        return
    nodes, leaves = region
    if len(leaves) == 1:
        yield nodes, next(iter(leaves))
    # Nodes were found from the output back: the last Slices read the earliest values.
    for cut in dict.fromkeys(n.input[0] for n in reversed(list(nodes.values())) if n.op_type == "Slice"):
        region = _collect_region(name, allowed, producer, inits, stop={cut})
        if region is not None and region[1] == {cut}:
            yield region[0], cut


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
    users = gu.consumers(g)
    outputs = gu.graph_outputs(g)
    shapes = gu.static_shapes(model)
    opset = gu.opset(model)
    rng = np.random.default_rng(0)
    replaced: dict[int, onnx.NodeProto] = {}
    dead: set[int] = set()
    fresh = gu.namer(g)

    def replacement(anchor, nodes_by_id, leaf):
        """(new node, its initializers) if the region computes what that one op computes."""
        out = anchor.output[0]
        in_shape, out_shape = shapes.get(leaf), shapes.get(out)
        if in_shape is None or out_shape is None or len(in_shape) != len(out_shape):
            return None
        # A symbolic dimension (the batch) must be one in both and is checked at size 2.
        if any((a is None) != (b is None) for a, b in zip(in_shape, out_shape)):
            return None
        in_shape = [2 if d is None else d for d in in_shape]
        out_shape = [2 if d is None else d for d in out_shape]
        inside = set(nodes_by_id)
        if inside & dead:
            return None
        # Every intermediate value must stay inside the region.
        if any(o != out and (o in outputs or any(id(u) not in inside for u in users.get(o, [])))
               for n in nodes_by_id.values() for o in n.output):
            return None
        grow = [o - i for o, i in zip(out_shape, in_shape)]
        x = rng.standard_normal(in_shape).astype(np.float32)
        if anchor.op_type == "Reshape" and sum(1 for d in grow if d) == 1:
            axis = next(k for k, d in enumerate(grow) if d)
            if out_shape[axis] != 2 * in_shape[axis]:
                return None
            ref = _upsample2x_reference(x, axis)
            scales = np.ones(len(in_shape), np.float32)
            scales[axis] = 2.0
            sc = fresh(out + "_scales")
            new = helper.make_node("Resize", [leaf, "", sc], [out], mode="linear",
                                   coordinate_transformation_mode="half_pixel", name=fresh(out + "_resize"))
            extra = {sc: numpy_helper.from_array(scales, sc)}
        elif anchor.op_type == "Concat" and any(grow) and all(d >= 0 and d % 2 == 0 for d in grow) and len(inside) > 1:
            half = [d // 2 for d in grow]
            if any(h >= s for h, s in zip(half, in_shape)):
                return None
            ref = np.pad(x, [(h, h) for h in half], mode="reflect")
            pads = fresh(out + "_pads")
            new = helper.make_node("Pad", [leaf, pads], [out], mode="reflect", name=fresh(out + "_pad"))
            extra = {pads: numpy_helper.from_array(np.array(half + half, np.int64), pads)}
        else:
            return None
        try:
            got = _run_region([n for n in g.node if id(n) in inside], leaf, x, out, inits, opset)
            via_op = _ort_single(new, {**inits, **extra}, x, opset)
        except Exception:  # noqa: BLE001 - a region the evaluators cannot run is left alone
            return None
        tol = 1e-6 * max(1.0, float(np.abs(ref).max()))
        if got.shape != ref.shape or np.abs(got - ref).max() > tol or np.abs(via_op - ref).max() > tol:
            return None
        return new, extra

    for anchor in list(g.node)[::-1]:  # from the graph's end: the largest region first
        if id(anchor) in dead or anchor.op_type not in ("Reshape", "Concat") or len(anchor.output) != 1:
            continue
        allowed = _UPSAMPLE_OPS if anchor.op_type == "Reshape" else _PAD_OPS
        for nodes_by_id, leaf in _candidate_regions(anchor.output[0], allowed, producer, inits):
            found = replacement(anchor, nodes_by_id, leaf)
            if found is not None:
                new, extra = found
                g.initializer.extend(extra.values())
                inits.update(extra)
                replaced[id(anchor)] = new
                dead.update(set(nodes_by_id) - {id(anchor)})
                break
    if not replaced:
        return False
    gu.splice(g, {**{i: [] for i in dead}, **{i: [node] for i, node in replaced.items()}})
    return True


def merge_resizes(model: onnx.ModelProto) -> bool:
    """Resize(linear, half_pixel) along one axis followed by one along another → a single Resize
    (separable bilinear interpolation is the same as 2-D bilinear)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    users = gu.consumers(g)
    outputs = gu.graph_outputs(g)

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
        name = gu.unique(g, n2.output[0] + "_scales2d")
        g.initializer.append(numpy_helper.from_array((s1 * s2).astype(np.float32), name))
        inits[name] = g.initializer[-1]
        n2.input[0], n2.input[2] = n1.input[0], name
        g.node.remove(n1)
        changed = True
    return changed


def merge_pads(model: onnx.ModelProto) -> bool:
    """Pad(reflect) of some axes followed by Pad(reflect) of other axes → one Pad (reflection
    padding is separable: padding H then W equals padding both at once, corners included)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    users = gu.consumers(g)
    outputs = gu.graph_outputs(g)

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
        name = gu.unique(g, p2.output[0] + "_pads")
        g.initializer.append(numpy_helper.from_array((a + b).astype(np.int64), name))
        inits[name] = g.initializer[-1]
        p2.input[0], p2.input[1] = p1.input[0], name
        g.node.remove(p1)
        changed = True
    return changed



def transposes_below_resize_and_pad(model: onnx.ModelProto) -> bool:
    """Transpose → Resize (constant scales) or Pad (constant pads) becomes Resize / Pad →
    Transpose, the scales or pads permuted to match (exact).

    For ONNX Runtime speed: its Transpose optimizer does not move Transposes through Resize, so
    the decoder's upsampling and padding would run on NHWC tensors between two Transposes each;
    moved below them, the Transposes meet their inverses and the library pass cancels them."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    users = gu.consumers(g)
    outputs = gu.graph_outputs(g)
    fresh = gu.namer(g)
    changed = False
    for t in list(g.node):
        if t.op_type != "Transpose" or t.output[0] in outputs or len(users.get(t.output[0], [])) != 1:
            continue
        c = users[t.output[0]][0]
        k = 2 if c.op_type == "Resize" else 1
        if c.op_type not in ("Resize", "Pad") or c.input[0] != t.output[0] or len(c.input) <= k:
            continue
        if c.input[k] not in inits or (c.op_type == "Resize" and c.input[1]) or \
                (c.op_type == "Pad" and len(c.input) > 3 and c.input[3]):
            continue
        perm = list(helper.get_attribute_value(t.attribute[0]))
        inv = [perm.index(a) for a in range(len(perm))]
        v = numpy_helper.to_array(inits[c.input[k]])
        v = v[inv] if c.op_type == "Resize" else np.concatenate([v[:len(perm)][inv], v[len(perm):][inv]])
        name = fresh(c.input[k] + "_t")
        g.initializer.append(numpy_helper.from_array(np.ascontiguousarray(v), name))
        inits[name] = g.initializer[-1]
        final, tmp = c.output[0], fresh(c.output[0] + "_pre_transpose")
        c.input[0], c.input[k], c.output[0] = t.input[0], name, tmp
        t.input[0], t.output[0] = tmp, final
        changed = True
    if changed:
        gu.toposort(g)
    return changed
