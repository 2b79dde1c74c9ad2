"""Process-wide settings that borejax's command-line programs choose for themselves.

Importing borejax changes nothing: no environment variable, JAX option or allocator. The programs
(`borejax-train`, `python -m borejax.train`, infer, evaluate, export, the tools) call
`program_defaults` first, before JAX starts.
Each default is announced on stderr in one line that names its switch; the user's own setting
always wins:

- two XLA:CPU flags (`XLA_CPU_DEFAULTS`; measured in BENCHMARKS.md with jaxlib 0.10, and only
  added under that series): off with `BOREJAX_XLA_DEFAULTS=0`, and a flag already named in
  `XLA_FLAGS` keeps the user's value;
- for training, a restart with jemalloc or glibc's huge pages (`borejax.hostmem`): off with
  `BOREJAX_JEMALLOC=0` / `BOREJAX_HUGEPAGES=0`, never when `LD_PRELOAD` is set;
- JAX's persistent compilation cache in `~/.cache/borejax/jax`: `BOREJAX_JAX_CACHE=DIR` moves it,
  `BOREJAX_JAX_CACHE=0` turns it off, `JAX_COMPILATION_CACHE_DIR` is used as it is.

The CPU defaults are skipped on a host where JAX will run on an accelerator (a GPU or TPU plugin
installed, or `JAX_PLATFORMS` naming another platform first): there they would not help.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import pathlib
import pkgutil
import sys
from typing import Callable, Mapping, MutableMapping

XLA_DEFAULTS_VAR = "BOREJAX_XLA_DEFAULTS"
CACHE_VAR = "BOREJAX_JAX_CACHE"
# - jaxlib 0.10 routes convolutions through its YNNPACK fusions by default; XLA's own kernels run a
#   3x3 conv's forward+backward faster on this project's CPUs (BENCHMARKS.md);
# - the concurrency-optimised scheduler orders the train step's many small ops so that both
#   threads find independent work.
XLA_CPU_DEFAULTS = ("--xla_cpu_experimental_ynn_fusion_type=", "--xla_cpu_enable_concurrency_optimized_scheduler=true")
XLA_DEFAULTS_JAXLIB = "0.10."


def _say(line: str) -> None:
    print(f"borejax: {line}", file=sys.stderr, flush=True)


def _installed_jax_plugins() -> list[str]:
    """Names of the JAX PJRT plugins installed (how JAX itself finds them), and libtpu."""
    names = {ep.name for ep in importlib.metadata.entry_points(group="jax_plugins")}
    spec = importlib.util.find_spec("jax_plugins")
    if spec is not None and spec.submodule_search_locations:
        names.update(m.name for m in pkgutil.iter_modules(spec.submodule_search_locations))
    if importlib.util.find_spec("libtpu") is not None:
        names.add("libtpu")
    return sorted(names)


def accelerator_host(environ: Mapping[str, str] | None = None, plugins: list[str] | None = None) -> str | None:
    """Why JAX will (probably) run on an accelerator here, decided without starting JAX; None on a
    CPU host. `JAX_PLATFORMS` decides when set (its first entry); else any installed plugin."""
    environ = os.environ if environ is None else environ
    platforms = environ.get("JAX_PLATFORMS") or environ.get("JAX_PLATFORM_NAME") or ""
    if platforms.strip():
        first = platforms.split(",")[0].strip().lower()
        return None if first == "cpu" else f"JAX_PLATFORMS={platforms}"
    plugins = _installed_jax_plugins() if plugins is None else plugins
    return f"JAX plugin {', '.join(plugins)} installed" if plugins else None


def _jaxlib_version() -> str:
    try:
        return importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return ""


def xla_cpu_flags(environ: Mapping[str, str], jaxlib: str | None = None) -> tuple[str | None, list[str]]:
    """(the XLA_FLAGS value with borejax's CPU defaults added, or None to leave it; the flags
    added). A flag the user already names keeps their value. Only for the jaxlib series the flags
    were measured with: XLA stops at start-up on a flag it does not know, and these are
    experimental."""
    if environ.get(XLA_DEFAULTS_VAR, "1") == "0":
        return None, []
    if not (_jaxlib_version() if jaxlib is None else jaxlib).startswith(XLA_DEFAULTS_JAXLIB):
        return None, []
    flags = environ.get("XLA_FLAGS", "")
    added = [f for f in XLA_CPU_DEFAULTS if f.split("=", 1)[0] not in flags]
    if not added:
        return None, []
    return " ".join([flags.strip(), *added]).strip(), added


def program_defaults(*, allocator: bool = False, cache: bool = False,
                     environ: MutableMapping[str, str] | None = None, say: Callable[[str], None] = _say) -> None:
    """The defaults of a borejax program; call it before JAX starts computing.

    `allocator=True` (training) may re-execute the process with jemalloc or huge pages
    (`borejax.hostmem.restart_for_xla_memory`); it is the first thing done, so nothing is lost.
    `cache=True` then enables the compilation cache (`enable_compilation_cache`; on any host).
    """
    environ = os.environ if environ is None else environ
    _cpu_defaults(allocator, environ, say)
    if cache:
        enable_compilation_cache(say=say)


def _cpu_defaults(allocator: bool, environ: MutableMapping[str, str], say: Callable[[str], None]) -> None:
    from borejax import hostmem

    accel = accelerator_host(environ)
    if accel:
        say(f"CPU defaults (XLA:CPU flags{', malloc restart' if allocator else ''}) skipped: {accel}; "
            "JAX_PLATFORMS=cpu applies them")
        return
    if allocator:
        if environ is os.environ:
            hostmem.restart_for_xla_memory()  # returns only when no restart is wanted
        say(f"malloc: {hostmem.allocator()} ({hostmem.describe_switches(environ)})")
    value, added = xla_cpu_flags(environ)
    if value is not None:
        environ["XLA_FLAGS"] = value
        say(f"XLA_FLAGS += {' '.join(added)} ({XLA_DEFAULTS_VAR}=0 leaves XLA_FLAGS alone)")


def compilation_cache_dir(environ: Mapping[str, str] | None = None) -> pathlib.Path | None:
    """Where borejax's programs keep JAX's compilation cache: None when `BOREJAX_JAX_CACHE=0` or
    when the user set `JAX_COMPILATION_CACHE_DIR` (JAX uses theirs)."""
    environ = os.environ if environ is None else environ
    choice = environ.get(CACHE_VAR, "")
    if choice == "0" or environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    return pathlib.Path(choice).expanduser() if choice else pathlib.Path.home() / ".cache" / "borejax" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None,
                             say: Callable[[str], None] = _say) -> pathlib.Path | None:
    """Points JAX's persistent compilation cache at `path` (default `compilation_cache_dir()`) and
    returns it; None when it is left to the user. Compiling the networks is most of a short
    command's time: with the cache a repeated or resumed command loads the compiled programs."""
    import jax

    cache = pathlib.Path(path) if path is not None else compilation_cache_dir()
    if cache is None:
        if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
            say(f"JAX compilation cache: {os.environ['JAX_COMPILATION_CACHE_DIR']} (JAX_COMPILATION_CACHE_DIR)")
        return None
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    # Programs that compile in under a second are cheaper to compile again than to store.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    say(f"JAX compilation cache: {cache} ({CACHE_VAR}=DIR moves it, {CACHE_VAR}=0 turns it off)")
    return cache


def distributed_launch(environ: Mapping[str, str] | None = None) -> str | None:
    """How this process was started with others, if it was: "borejax" (BOREJAX_COORDINATOR set),
    "slurm" (srun with more than one task) or "openmpi" (mpirun with more than one rank); None for
    a single process. For SLURM and Open MPI `jax.distributed.initialize()` finds the rest itself."""
    environ = os.environ if environ is None else environ

    def count(*names: str) -> int:
        for name in names:
            try:
                return int(environ[name].split("(")[0])  # SLURM writes e.g. "4(x2)" in some variables
            except (KeyError, ValueError):
                continue
        return 1

    if environ.get("BOREJAX_COORDINATOR"):
        return "borejax"
    if "SLURM_JOB_ID" in environ and "SLURM_PROCID" in environ and count("SLURM_STEP_NUM_TASKS", "SLURM_NTASKS") > 1:
        return "slurm"
    if "OMPI_COMM_WORLD_RANK" in environ and count("OMPI_COMM_WORLD_SIZE") > 1:
        return "openmpi"
    return None
