"""Timing helpers shared by the bench sections: what each number means is stated where it is made."""

from __future__ import annotations

import os
import platform
import statistics
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp


def block(tree: Any) -> Any:
    return jax.block_until_ready(tree)


def time_call(fn: Callable[[], Any], *, warmup: int = 3, iters: int = 20) -> dict[str, float]:
    """Wall time of `fn()` (blocked until its results are ready): median, min and max of `iters`
    runs after `warmup` untimed runs, in milliseconds."""
    for _ in range(warmup):
        block(fn())
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        block(fn())
        times.append((time.perf_counter() - start) * 1e3)
    return {"median_ms": statistics.median(times), "min_ms": min(times), "max_ms": max(times), "iters": iters}


def compile_timed(jitted: Any, *args: Any) -> tuple[Any, float, float]:
    """(compiled, trace+lower seconds, XLA compile seconds) of a `jax.jit` function for `args`."""
    start = time.perf_counter()
    lowered = jitted.lower(*args)
    mid = time.perf_counter()
    compiled = lowered.compile()
    return compiled, mid - start, time.perf_counter() - mid


def flops_of(compiled: Any) -> float | None:
    """FLOPs of one call from XLA's cost analysis (None if the backend gives none)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    return float(cost["flops"])


def matmul_peak_gflops(n: int = 2048, *, iters: int = 10) -> float:
    """GFLOP/s of a jitted n x n float32 matmul (2·n³ FLOPs a call), median of `iters` runs:
    the reference for "fraction of peak" in the same run, on the same (possibly loaded) machine."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
    matmul = jax.jit(jnp.matmul)
    stats = time_call(lambda: matmul(a, b), warmup=2, iters=iters)
    return 2.0 * n**3 / (stats["median_ms"] * 1e-3) / 1e9


def _cpuinfo() -> str | None:
    try:
        with open("/proc/cpuinfo") as f:
            return f.read()
    except OSError:
        return None


def isa(info: str | None = None) -> list[str]:
    """The vector-ISA flags of /proc/cpuinfo that set the float32 and bfloat16 peak ([] if none or unreadable)."""
    info = _cpuinfo() if info is None else info
    flags = next((ln.split(":", 1)[1].split() for ln in (info or "").splitlines() if ln.startswith("flags")), [])
    return [f for f in ("avx2", "avx_vnni", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16") if f in flags]


def cpu_model() -> str:
    """The CPU's model name and the vector ISA that sets its float32 and bfloat16 peak, from
    /proc/cpuinfo: this machine kind has been an AVX-512/AMX Xeon, an AVX-512 EPYC and an AVX2-only
    EPYC, far apart in matmul speed, so a step time means little without it."""
    info = _cpuinfo()
    if info is None:
        return platform.processor() or platform.machine()
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "")
    return f"{model or platform.machine()} ({' '.join(isa(info)) or 'no AVX2'})"


def machine() -> dict[str, Any]:
    """Where the numbers came from."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "load_avg_1min_at_start": load,
    }


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str]]) -> str:
    """`columns`: (key, header) pairs; floats print with 3 significant digits past the point."""

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 100 else f"{v:.1f}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(h for _, h in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(k)) for k, _ in columns) + " |" for r in rows]
    return "\n".join(lines)
