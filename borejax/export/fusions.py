"""DepthNet's own graph rewrites: op-level patterns that the generic clean-up does not fuse.

Each is exact up to float rounding and says whom it is for (TensorRT parsing or ONNX Runtime
speed). ``borejax.export.graph.optimize`` runs them around the library clean-up.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper

from borejax.export import _graph as gu


def _hardsigmoid_factor(mul: onnx.NodeProto, producer: dict, single_use) -> onnx.NodeProto | None:
    """The HardSigmoid(x; alpha=1/6, beta=1/2) of ``mul`` = x · HardSigmoid(x), or None."""
    if mul.op_type != "Mul" or len(mul.input) != 2:
        return None
    for j in (0, 1):
        hs = producer.get(mul.input[j])
        if hs is None or hs.op_type != "HardSigmoid" or hs.input[0] != mul.input[1 - j] or not single_use(hs.output[0]):
            continue
        attrs = {a.name: a.f for a in hs.attribute}
        if abs(attrs.get("alpha", 0.2) - 1 / 6) < 1e-6 and abs(attrs.get("beta", 0.5) - 0.5) < 1e-6:
            return hs
    return None


def fuse_hardswish(model: onnx.ModelProto) -> bool:
    """x · clip(x + 3, 0, 6) · (1/6) (or / 6), and x · HardSigmoid(x; 1/6, 1/2), → HardSwish(x).

    For TensorRT: one activation layer instead of four ops. The first form is jax's; the second
    is what ONNX Runtime leaves, since it inlines HardSwish (an ONNX function) into HardSigmoid
    and Mul while loading a graph, the library clean-up included: this pass runs again after it.
    """
    g = model.graph
    consts = gu.consts(g)
    users = gu.consumers(g)
    outputs = gu.graph_outputs(g)
    producer = {o: n for n in g.node for o in n.output}

    def const_is(name: str, value: float) -> bool:
        return name in consts and consts[name].size == 1 and abs(float(consts[name].reshape(())) - value) < 1e-6

    def single_use(name: str) -> bool:
        return len(users.get(name, [])) == 1 and name not in outputs

    remove: set[int] = set()
    new_nodes: list[tuple[int, onnx.NodeProto]] = []  # (id of the node it replaces, HardSwish)
    for last in g.node:
        hs = _hardsigmoid_factor(last, producer, single_use) if id(last) not in remove else None
        if hs is not None:
            remove.update({id(last), id(hs)})
            new_nodes.append((id(last), helper.make_node("HardSwish", [hs.input[0]], [last.output[0]],
                                                   name=gu.unique(g, hs.output[0] + "_hardswish"))))
            continue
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
            new_nodes.append((id(last), helper.make_node("HardSwish", [a], [last.output[0]],
                                                   name=gu.unique(g, mul.name + "_hardswish"))))
            break
    if not new_nodes:
        return False
    gu.splice(g, {**{i: [] for i in remove}, **{i: [node] for i, node in new_nodes}})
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
        """The values of an initializer, also behind Reshape / Unsqueeze / Squeeze (the pass runs
        before constant folding; those ops change the shape, not the values)."""
        n = producer.get(name)
        while name not in inits and n is not None and n.op_type in ("Reshape", "Unsqueeze", "Squeeze"):
            name, n = n.input[0], producer.get(n.input[0])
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
                shapes = gu.static_shapes(model)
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
            sc = gu.unique(g, f"{add.output[0]}_ln_scale")
            bi = gu.unique(g, f"{add.output[0]}_ln_bias")
            g.initializer.extend([numpy_helper.from_array(scale.reshape(size).astype(np.float32), sc),
                                  numpy_helper.from_array(bias.reshape(size).astype(np.float32), bi)])
            ln = helper.make_node("LayerNormalization", [x, sc, bi], [add.output[0]], axis=-1, epsilon=eps,
                                  name=gu.unique(g, add.name + "_layernorm"))
            g.node.insert(list(g.node).index(add), ln)
            g.node.remove(add)
            fused += 1
            break
    return fused > 0


def canonical_gelu(model: onnx.ModelProto) -> bool:
    """jax's exact GELU, 0.5·x · (1 + erf(x · 0.7071…)), rewritten in the form PyTorch exports,
    x · (1 + erf(x / 1.4142…)) · 0.5: the pattern ONNX Runtime (and TensorRT) fuse into one GELU
    kernel. Equal up to float rounding (one ulp in the scaled argument)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    users = gu.consumers(g)
    outputs = gu.graph_outputs(g)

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

    fresh = gu.namer(g)

    consts = {}

    def const(value: float) -> str:
        if value not in consts:
            consts[value] = fresh(f"gelu_const_{value:g}".replace(".", "_"))
            g.initializer.append(numpy_helper.from_array(np.array(value, np.float32), consts[value]))
        return consts[value]

    new_nodes: dict[int, list[onnx.NodeProto]] = {}  # id of the node replaced → its nodes
    for last in g.node:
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
            new_nodes[id(last)] = [
                helper.make_node("Div", [x, const(1.4142135623730951)], [a]),
                helper.make_node("Erf", [a], [e]),
                helper.make_node("Add", [e, const(1.0)], [p1]),
                helper.make_node("Mul", [x, p1], [q]),
                helper.make_node("Mul", [q, const(0.5)], [last.output[0]]),
            ]
            break
    if not new_nodes:
        return False
    gu.splice(g, new_nodes, reorder=False)
    return True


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
    shapes = gu.static_shapes(model)
    fresh = gu.namer(g)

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


def softmax_last_axis(model: onnx.ModelProto) -> bool:
    """Softmax over a non-last axis whose only consumer is a Transpose → Transpose first, then a
    Softmax over the axis it moved (exact). ONNX Runtime's Softmax is fast on the last axis and
    transposes internally otherwise."""
    g = model.graph
    users = gu.consumers(g)
    outputs = gu.graph_outputs(g)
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
        gu.toposort(g)
    return changed

