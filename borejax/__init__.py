"""borejax: BoRe-Depth in JAX/Flax."""

import os as _os

__version__ = "0.1.0"

# Two XLA:CPU defaults, each measured on this project's 2-core CPUs (BENCHMARKS.md):
# - jaxlib 0.10 routes convolutions through its YNNPACK library fusions by default; XLA's own
#   kernels run a 3x3 conv's forward+backward about 2x faster ("Train step: XLA:CPU's YNNPACK
#   fusions off");
# - the concurrency-optimised scheduler orders the train step's thousands of small ops so that the
#   two threads find independent work ("Train step: BatchNorm, depthwise ops, scheduler").
# XLA reads XLA_FLAGS once, when JAX creates its CPU client, so this only takes effect when
# borejax is imported before JAX first computes (every borejax command does so). A flag the user
# names in XLA_FLAGS wins; BOREJAX_XLA_DEFAULTS=0 leaves XLA_FLAGS untouched.
XLA_CPU_DEFAULTS = ("--xla_cpu_experimental_ynn_fusion_type=", "--xla_cpu_enable_concurrency_optimized_scheduler=true")


def _apply_xla_defaults() -> None:
    if _os.environ.get("BOREJAX_XLA_DEFAULTS", "1") == "0":
        return
    flags = _os.environ.get("XLA_FLAGS", "")
    for flag in XLA_CPU_DEFAULTS:
        if flag.split("=", 1)[0] not in flags:
            flags = f"{flags} {flag}".strip()
    _os.environ["XLA_FLAGS"] = flags


_apply_xla_defaults()
