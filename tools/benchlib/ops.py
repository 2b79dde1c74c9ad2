"""Section `ops`: each fast CPU kernel (borejax.ops.cpu) against its plain reference
(borejax.ops.plain) at the shapes DepthNet calls it with, so that a kernel can be retired when
XLA:CPU's own lowering catches up (rerun it on each new jaxlib).

  python tools/bench.py ops --json benchmarks/ops.json
  python tools/bench.py ops --quick               # the commonest shape of each op, 3 rounds

The shapes come from tracing DepthNet once per case with an op set that records its calls:
`train` is the train step's depth net (3 frames × `--batch` images, training-mode BatchNorm),
forward and forward+backward; `infer` is one image, forward. Of the calls where the CPU op set
runs a kernel of its own (its conv is lax's except on tiny maps), each op's `--top` shapes by
calls × elements (its arrays' sizes, in and out) are timed, jitted, CPU and PLAIN alternating in
one process (median over `--rounds`).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import statistics
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchlib import common

DESCRIPTION = "each fast CPU op against its plain reference at DepthNet's shapes (jit, forward and backward)"
FRAMES = 3  # the target and two reference frames per sample: the train step's depth net sees 3 × batch images
COLUMNS = [("case", "case"), ("op", "op"), ("shape", "arrays (N·H·W·C; kernels)"), ("calls", "calls"),
           ("pass", "pass"), ("cpu_ms", "CPU ms"), ("plain_ms", "plain ms"), ("speedup", "plain / CPU")]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--encoder", default="mpvit_tiny", help="DepthNet encoder (default: mpvit_tiny)")
    parser.add_argument("--size", default="256x320", help="input HxW (default: 256x320)")
    parser.add_argument("--batch", type=int, default=4, help="train-step batch (default: 4, so 12 images)")
    parser.add_argument("--cases", default="train,infer", help="comma-separated: train, infer (default: both)")
    parser.add_argument("--ops", default="", help="comma-separated Ops fields (default: every one with a kernel)")
    parser.add_argument("--top", type=int, default=3, help="shapes per op and case (default: 3; --quick: 1)")
    parser.add_argument("--rounds", type=int, default=20, help="timed rounds (default: 20; --quick: 3)")


@dataclasses.dataclass(frozen=True)
class Call:
    """One distinct call of an op: its arguments with the arrays replaced by their shapes."""

    op: str
    tree: Any  # the treedef of (args, kwargs)
    leaves: tuple  # jax.ShapeDtypeStruct for each array, the value itself for a static argument

    def arrays(self) -> list[jax.ShapeDtypeStruct]:
        return [v for v in self.leaves if isinstance(v, jax.ShapeDtypeStruct)]

    def bind(self, op_set):
        """fn(*arrays) calling `op_set`'s op with this call's static arguments."""
        def fn(*arrays):
            it = iter(arrays)
            args, kwargs = self.tree.unflatten([next(it) if isinstance(v, jax.ShapeDtypeStruct) else v
                                                for v in self.leaves])
            return getattr(op_set, self.op)(*args, **kwargs)
        return fn

    def label(self) -> str:
        arrays = [a for a in self.arrays() if a.ndim > 1]  # the biases and scales say nothing
        return "; ".join("x".join(map(str, a.shape)) for a in arrays)


def _static(v):
    return jax.ShapeDtypeStruct(v.shape, v.dtype) if isinstance(v, jax.Array) else v


def model_calls(encoder: str, images: int, size: tuple[int, int], train: bool,
                fields: list[str]) -> collections.Counter:
    """Counter of `Call`s that DepthNet(CPU ops) makes on `images` images of `size`: traced only."""
    from borejax import ops
    from borejax.models import DepthNet

    calls: collections.Counter = collections.Counter()

    def recording(name, fn):
        def record(*args, **kwargs):
            leaves, tree = jax.tree.flatten((args, kwargs))
            calls[Call(name, tree, tuple(map(_static, leaves)))] += 1
            return fn(*args, **kwargs)
        return record

    op_set = dataclasses.replace(ops.CPU, name="recording", **{f: recording(f, getattr(ops.CPU, f)) for f in fields})
    model = DepthNet(encoder=encoder, ops=op_set)
    small = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    variables = jax.eval_shape(lambda x: model.init(jax.random.PRNGKey(0), x), small)
    calls.clear()
    x = jax.ShapeDtypeStruct((images, *size, 3), jnp.float32)
    jax.eval_shape(lambda v, x: model.apply(v, x, train=train, mutable=["batch_stats"] if train else False),
                   variables, x)
    return calls


def _differs(call: Call, cpu, plain) -> bool:
    """Whether the CPU op set runs its own kernel for this call (its conv is lax's but on tiny maps)."""
    return str(jax.make_jaxpr(call.bind(cpu))(*call.arrays())) != str(jax.make_jaxpr(call.bind(plain))(*call.arrays()))


def _elements(call: Call, op_set) -> int:
    out = jax.eval_shape(call.bind(op_set), *call.arrays())
    return sum(int(np.prod(a.shape)) for a in call.arrays() + jax.tree.leaves(out))


def _programs(call: Call, op_set, backward: bool):
    """(jitted program, its extra arguments): the cotangents are arguments too, since a constant
    one would let XLA fold part of the backward pass away at compile time."""
    fn = call.bind(op_set)
    if not backward:
        return jax.jit(fn), []
    outs = jax.eval_shape(fn, *call.arrays())
    cts = jax.tree.map(lambda a: jnp.asarray(np.random.default_rng(1).standard_normal(a.shape), a.dtype), outs)

    def forward_backward(cts, *arrays):
        y, vjp = jax.vjp(fn, *arrays)
        return y, vjp(cts)
    return jax.jit(forward_backward), [cts]


def _interleaved(programs: dict, args: list, rounds: int, warmup: int) -> dict[str, float]:
    """Median ms of each (program, extra arguments), one call each per round, the order reversed
    every other round."""
    for fn, extra in programs.values():
        for _ in range(warmup):
            common.block(fn(*extra, *args))
    times: dict[str, list[float]] = {k: [] for k in programs}
    for r in range(rounds):
        for k in (list(programs) if r % 2 == 0 else list(programs)[::-1]):
            fn, extra = programs[k]
            start = time.perf_counter()
            common.block(fn(*extra, *args))
            times[k].append((time.perf_counter() - start) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def run(args: argparse.Namespace) -> dict[str, Any]:
    import jaxlib

    from borejax import ops

    top, rounds, warmup = (1, 3, 1) if args.quick else (args.top, args.rounds, 3)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    kernels = [f.name for f in dataclasses.fields(ops.Ops)
               if f.name != "name" and getattr(ops.CPU, f.name) is not getattr(ops.PLAIN, f.name)]
    fields = [f for f in args.ops.split(",") if f] or kernels
    unknown = sorted(set(fields) - set(kernels))
    if unknown:
        raise SystemExit(f"bench ops: {', '.join(unknown)}: not an op with a CPU kernel ({', '.join(kernels)})")
    cases = {"train": (FRAMES * args.batch, True, (False, True)), "infer": (1, False, (False,))}
    rows, model = [], {}
    for case in [c for c in args.cases.split(",") if c]:
        if case not in cases:
            raise SystemExit(f"bench ops: --cases {case!r}: not one of {', '.join(cases)}")
        images, train, passes = cases[case]
        calls = model_calls(args.encoder, images, size, train, fields)
        label = f"{case} {images}x{size[0]}x{size[1]}"
        own = {c for c in calls if _differs(c, ops.CPU, ops.PLAIN)}
        model[label] = {f: {"calls": sum(n for c, n in calls.items() if c.op == f),
                            "shapes": sum(1 for c in calls if c.op == f),
                            "kernel_calls": sum(n for c, n in calls.items() if c.op == f and c in own)} for f in fields}
        for field in fields:
            ranked = sorted((c for c in own if c.op == field), key=lambda c: -calls[c] * _elements(c, ops.PLAIN))
            for call in ranked[:top]:
                rng = np.random.default_rng(0)
                arrays = [jnp.asarray(rng.standard_normal(a.shape), a.dtype) for a in call.arrays()]
                for backward in passes:
                    ms = _interleaved({"cpu": _programs(call, ops.CPU, backward),
                                       "plain": _programs(call, ops.PLAIN, backward)}, arrays, rounds, warmup)
                    rows.append({"case": label, "op": field, "shape": call.label(), "calls": calls[call],
                                 "pass": "forward+backward" if backward else "forward", "cpu_ms": ms["cpu"],
                                 "plain_ms": ms["plain"], "speedup": ms["plain"] / ms["cpu"]})
    isa = common.isa()
    notes = [f"jaxlib {jaxlib.__version__}, ISA {' '.join(isa) or 'no AVX2'}; encoder {args.encoder}",
             f"each op's {top} commonest shape(s) by calls × elements among those where the CPU op set runs a "
             f"kernel of its own; median of {rounds} alternating rounds after {warmup} warm-up call(s); "
             "`calls`: how often DepthNet calls the op with that shape"]
    return {"rows": rows, "columns": COLUMNS, "jaxlib": jaxlib.__version__, "isa": isa, "model_calls": model,
            "notes": notes}
