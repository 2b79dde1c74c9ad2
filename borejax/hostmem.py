"""Keep XLA:CPU's per-step temporaries in memory: jemalloc when the system has it, else glibc's
transparent huge pages (`glibc.malloc.hugetlb=1`).

XLA:CPU allocates an executable's temporaries (several GB for the stage-2 train step at 256x320)
with malloc on every call and frees them after it. glibc serves blocks that large with a fresh mmap
and unmaps them on free, so every step faults all of that memory in again, 4 KB at a time. On a
virtual machine whose balloon reports free pages to the host (this project's machines do), memory
that stays free for a few seconds is handed back to the host, and touching it again is several
times slower (`python tools/bench.py hostmem` measures it; BENCHMARKS.md).

- **jemalloc** (`libjemalloc.so.2`, e.g. Debian's `libjemalloc2`), preloaded with
  `MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1`, keeps freed memory for reuse: after the
  first step almost no page is faulted again. Peak RSS stays at its high-water mark. Adding
  `thp:always` makes the step faster but compiles slower, so it is left to the user's own
  MALLOC_CONF.
- **glibc's huge pages** otherwise: the same memory is faulted in as 2 MB pages, 512 times fewer
  faults.

The dynamic loader and glibc read these settings at process start only, so `python -m
borejax.train` restarts itself (execve: same process id and arguments) with them before anything
else is imported. Environment: `BOREJAX_JEMALLOC=0` skips jemalloc, `BOREJAX_JEMALLOC=PATH` names
the library; `BOREJAX_HUGEPAGES=0` skips glibc's huge pages. Any `LD_PRELOAD` the user set means
no restart at all; a `MALLOC_CONF` or a `glibc.malloc.hugetlb` tunable the user set is kept.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
from typing import Mapping

TUNABLE = "glibc.malloc.hugetlb"
ENV_VAR = "BOREJAX_HUGEPAGES"
JEMALLOC_VAR = "BOREJAX_JEMALLOC"
# Never give freed pages back to the kernel (no decay).
JEMALLOC_CONF = "dirty_decay_ms:-1,muzzy_decay_ms:-1"
JEMALLOC_PATHS = tuple(f"{d}/libjemalloc.so.2" for d in (
    "/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib"))
THP_SETTING = "/sys/kernel/mm/transparent_hugepage/enabled"


def _glibc_version() -> tuple[int, ...]:
    name, version = platform.libc_ver()
    if name != "glibc":
        return ()
    try:
        return tuple(int(v) for v in version.split("."))
    except ValueError:
        return ()


def _thp_available(path: str = THP_SETTING) -> bool:
    try:
        with open(path) as f:
            return "[never]" not in f.read()
    except OSError:
        return False


def find_jemalloc(environ: Mapping[str, str], paths: tuple[str, ...] = JEMALLOC_PATHS) -> str | None:
    """The jemalloc library to preload: `BOREJAX_JEMALLOC` if it names one, else the first of
    `paths` that exists; None when `BOREJAX_JEMALLOC=0` or none is found."""
    choice = environ.get(JEMALLOC_VAR, "")
    if choice == "0":
        return None
    if choice not in ("", "1"):
        if not os.path.isfile(choice):
            raise SystemExit(f"{JEMALLOC_VAR}={choice}: no such file (expected the path of libjemalloc.so.2, "
                             "or 0 to run without jemalloc)")
        return choice
    return next((p for p in paths if os.path.isfile(p)), None)


def hugepage_environ(environ: Mapping[str, str], glibc: tuple[int, ...] | None = None,
                     thp: bool | None = None) -> dict[str, str] | None:
    """The environment with glibc's huge-page tunable added, or None when it is not wanted.

    A GLIBC_TUNABLES the user set is kept and the tunable appended to it; a value the user gave
    `glibc.malloc.hugetlb` (0 included) is left alone.
    """
    tunables = environ.get("GLIBC_TUNABLES", "")
    if environ.get(ENV_VAR, "1") == "0" or TUNABLE in tunables:
        return None
    glibc = _glibc_version() if glibc is None else glibc
    if glibc < (2, 35):  # the tunable appeared in glibc 2.35; () off glibc
        return None
    if not (_thp_available() if thp is None else thp):
        return None
    return {**environ, "GLIBC_TUNABLES": f"{tunables}:{TUNABLE}=1" if tunables else f"{TUNABLE}=1"}


def restart_environ(environ: Mapping[str, str], jemalloc: str | None | bool = True,
                    glibc: tuple[int, ...] | None = None, thp: bool | None = None) -> dict[str, str] | None:
    """The environment to restart with, or None when no restart is wanted.

    `jemalloc`: True looks the library up (`find_jemalloc`); a path or None decides it (tests).
    """
    if environ.get("LD_PRELOAD", "").strip():  # already restarted, or the user's own preload: theirs wins
        return None
    lib = find_jemalloc(environ) if jemalloc is True else jemalloc
    if lib and platform.system() == "Linux":
        env = {**environ, "LD_PRELOAD": lib}
        env.setdefault("MALLOC_CONF", JEMALLOC_CONF)
        return env
    return hugepage_environ(environ, glibc, thp)


def describe_switches(environ: Mapping[str, str]) -> str:
    """The switches of the restart, for the line a program prints about its malloc."""
    if environ.get("LD_PRELOAD", "").strip() and "jemalloc" not in allocator():
        return "LD_PRELOAD is set: left as it is"
    return f"{JEMALLOC_VAR}=0 / {ENV_VAR}=0 turn borejax's choice off; an LD_PRELOAD of yours disables it"


def allocator() -> str:
    """What this process's malloc is, in words: "jemalloc", "glibc, huge pages" or "glibc"."""
    try:
        if hasattr(ctypes.CDLL(None), "mallctl"):  # jemalloc's control call: it is loaded
            return "jemalloc"
    except OSError:  # no dynamic symbol table to look in
        pass
    return "glibc, huge pages" if TUNABLE + "=1" in os.environ.get("GLIBC_TUNABLES", "") else "glibc"


def restart_for_xla_memory() -> None:
    """Re-executes this Python process with jemalloc or glibc's huge pages, when that is wanted.

    Call it first thing in a program's `__main__` block, before JAX is imported: the restart
    throws the process image away, so work done before it is lost.
    """
    env = restart_environ(os.environ)
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)  # interpreter options kept
