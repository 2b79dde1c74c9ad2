"""Small read / write helpers on an ``onnx.GraphProto``, shared by the model-specific passes."""

from __future__ import annotations

import collections

import numpy as np
import onnx
from onnx import numpy_helper


def consts(graph: onnx.GraphProto) -> dict[str, np.ndarray]:
    return {t.name: numpy_helper.to_array(t) for t in graph.initializer}


def consumers(graph: onnx.GraphProto) -> dict[str, list[onnx.NodeProto]]:
    users: dict[str, list[onnx.NodeProto]] = collections.defaultdict(list)
    for n in graph.node:
        for i in n.input:
            if i:
                users[i].append(n)
    return users


def graph_outputs(graph: onnx.GraphProto) -> set[str]:
    return {o.name for o in graph.output}


def unique(graph: onnx.GraphProto, base: str) -> str:
    taken = {o for n in graph.node for o in n.output} | {t.name for t in graph.initializer}
    taken |= {i.name for i in graph.input}
    k, name = 0, base
    while name in taken:
        k += 1
        name = f"{base}_{k}"
    return name


def splice(graph: onnx.GraphProto, changes: dict[int, list[onnx.NodeProto]], *, reorder: bool = True) -> None:
    """Rewrite ``graph.node`` in place: each node whose ``id()`` is a key of ``changes`` becomes
    that list of nodes (an empty list removes it); then, with ``reorder``, topological order. The
    ids must be of node objects the caller still holds (its producer map does), so none is reused."""
    kept = [m for n in graph.node for m in changes.get(id(n), [n])]
    del graph.node[:]
    graph.node.extend(kept)
    if reorder:
        toposort(graph)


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


def static_shapes(model: onnx.ModelProto) -> dict[str, list[int | None]]:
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


def opset(model: onnx.ModelProto) -> int:
    return next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))



def namer(graph: onnx.GraphProto):
    """A ``fresh(base)`` that returns names no value, initializer or input of ``graph`` has yet."""
    taken = {o for n in graph.node for o in n.output} | {t.name for t in graph.initializer}
    taken |= {i.name for i in graph.input}

    def fresh(base: str) -> str:
        k, name = 0, base
        while name in taken:
            k += 1
            name = f"{base}_{k}"
        taken.add(name)
        return name

    return fresh
