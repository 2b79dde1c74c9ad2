"""`python -m borejax.train` restarts itself with jemalloc or glibc's huge pages for malloc
(borejax/hostmem.py); the requirements are ranges with a lock beside them; tools/gpu_check.sh
prepares the dependency pin it needs. (The programs' other defaults: tests/test_runtime.py.)"""

import json
import os
import pathlib
import subprocess
import sys
import tomllib

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

def test_hugepage_environ():
    from borejax import hostmem

    on = dict(glibc=(2, 36), thp=True)
    assert hostmem.hugepage_environ({"A": "1"}, **on) == {"A": "1", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    # The user's other tunables are kept; their own hugetlb value (0 too) is left alone.
    assert hostmem.hugepage_environ({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, **on)["GLIBC_TUNABLES"] == \
        "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    assert hostmem.hugepage_environ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, **on) is None
    assert hostmem.hugepage_environ({"BOREJAX_HUGEPAGES": "0"}, **on) is None
    assert hostmem.hugepage_environ({}, glibc=(2, 34), thp=True) is None  # no such tunable before 2.35
    assert hostmem.hugepage_environ({}, glibc=(), thp=True) is None  # not glibc
    assert hostmem.hugepage_environ({}, glibc=(2, 36), thp=False) is None  # kernel THP "never"


def test_restart_environ(tmp_path):
    from borejax import hostmem

    lib = str(tmp_path / "libjemalloc.so.2")
    assert hostmem.restart_environ({"A": "1"}, jemalloc=lib) == \
        {"A": "1", "LD_PRELOAD": lib, "MALLOC_CONF": hostmem.JEMALLOC_CONF}
    # Their own MALLOC_CONF is kept; any LD_PRELOAD of theirs (or ours, after the restart) means no restart.
    env = hostmem.restart_environ({"MALLOC_CONF": "narenas:2"}, jemalloc=lib)
    assert env["LD_PRELOAD"] == lib and env["MALLOC_CONF"] == "narenas:2"
    assert hostmem.restart_environ({"LD_PRELOAD": "libtcmalloc.so"}, jemalloc=lib) is None
    assert hostmem.restart_environ({"LD_PRELOAD": "libtcmalloc.so"}, jemalloc=None, glibc=(2, 36), thp=True) is None
    assert hostmem.restart_environ({"LD_PRELOAD": "/opt/libjemalloc.so"}, jemalloc=lib) is None  # done already
    # Without jemalloc: glibc's huge pages, by hugepage_environ's rules.
    assert hostmem.restart_environ({}, jemalloc=None, glibc=(2, 36), thp=True) == {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    assert hostmem.restart_environ({}, jemalloc=None, glibc=(2, 34), thp=True) is None

    assert hostmem.find_jemalloc({}, paths=(str(tmp_path / "missing.so"), lib)) is None
    open(lib, "w").close()
    assert hostmem.find_jemalloc({}, paths=(str(tmp_path / "missing.so"), lib)) == lib
    assert hostmem.find_jemalloc({"BOREJAX_JEMALLOC": "0"}, paths=(lib,)) is None
    assert hostmem.find_jemalloc({"BOREJAX_JEMALLOC": lib}, paths=()) == lib
    with pytest.raises(SystemExit, match="BOREJAX_JEMALLOC=/nonexistent/libjemalloc.so.2: no such file"):
        hostmem.find_jemalloc({"BOREJAX_JEMALLOC": "/nonexistent/libjemalloc.so.2"})
    # A library named otherwise is recognised by its path after the restart (no restart loop).
    other = str(tmp_path / "libje.so")
    assert hostmem.restart_environ({"LD_PRELOAD": other}, jemalloc=other) is None
    assert hostmem.restart_environ({"LD_PRELOAD": "liba.so libjemalloc.so.2"}, jemalloc=lib) is None


# After `restart_for_xla_memory()` (as `python -m borejax.train` calls it first), counts the page
# faults of calls to a jitted function with a 128 MB temporary, which XLA:CPU allocates anew each call.
RESTARTED = """
import json, os, resource
from borejax import hostmem
hostmem.restart_for_xla_memory()
import jax, jax.numpy as jnp
x = jnp.ones((1 << 22, 8), jnp.float32)
w = jnp.ones((8, 8), jnp.float32)
f = jax.jit(lambda x, w: jnp.tanh((x @ w).T).sum())  # the product (128 MB) is a temporary
temp = f.lower(x, w).compile().memory_analysis().temp_size_in_bytes
faults = []
for _ in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    f(x, w).block_until_ready()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps([os.getpid(), hostmem.allocator(), temp // 4096, faults[1:]]))
"""


def _run_restarted(**env):
    drop = ("GLIBC_TUNABLES", "LD_PRELOAD", "MALLOC_CONF", "BOREJAX_HUGEPAGES", "BOREJAX_JEMALLOC")
    full = {k: v for k, v in os.environ.items() if k not in drop}
    proc = subprocess.Popen([sys.executable, "-c", RESTARTED], env=dict(full, **env), stdout=subprocess.PIPE, text=True)
    out = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0
    pid, name, pages, faults = json.loads(out)
    assert pid == proc.pid  # restarted in place: same process
    assert pages > 30_000
    return name, pages, faults


def _hugepages_unavailable() -> bool:
    from borejax import hostmem

    return hostmem.hugepage_environ({}) is None


@pytest.mark.skipif(_hugepages_unavailable(), reason="needs Linux, glibc >= 2.35 and kernel THP not 'never'")
def test_restart_with_hugepages_cuts_page_faults():
    name, pages, faults = _run_restarted(BOREJAX_JEMALLOC="0")
    assert name == "glibc, huge pages" and max(faults) < pages // 10, (faults, pages)  # at least 10x fewer
    name, pages, faults = _run_restarted(BOREJAX_JEMALLOC="0", BOREJAX_HUGEPAGES="0")
    assert name == "glibc" and min(faults) > pages // 2, (faults, pages)  # a fault per 4 KB page


def _jemalloc_missing() -> bool:
    from borejax import hostmem

    return hostmem.find_jemalloc({}) is None


@pytest.mark.skipif(_jemalloc_missing(), reason="needs libjemalloc.so.2 (Debian: apt-get install libjemalloc2)")
def test_restart_with_jemalloc_keeps_temporaries():
    # Found on the system, jemalloc is the default; the freed temporary is reused, not faulted in again.
    # Now and then a call allocates before XLA has freed the previous call's temporary and gets a
    # fresh block (seen: 2 calls in 30), hence the median.
    name, pages, faults = _run_restarted()
    assert name == "jemalloc" and sorted(faults)[len(faults) // 2] < pages // 100, (faults, pages)


REPO = pathlib.Path(__file__).resolve().parents[1]


def _pyproject_requirements() -> list[Requirement]:
    """Every requirement pyproject names: the dependencies and each extra's."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    return [Requirement(r) for r in project["dependencies"] + sum(project["optional-dependencies"].values(), [])]


def test_gpu_check_script_prepares_the_pinned_ml_collections():
    """tools/gpu_check.sh parses as bash, and the wheel its header tells a session to download is
    the ml_collections version the lock pins (the device image lacks that package)."""
    script = REPO / "tools" / "gpu_check.sh"
    subprocess.run(["bash", "-n", str(script)], check=True)
    (pin,) = [line for line in (REPO / "requirements-lock.txt").read_text().splitlines()
              if canonicalize_name(line.split("==")[0]) == "ml-collections"]
    assert f"-d .whl ml_collections=={pin.split('==')[1]}" in script.read_text()


def test_pyproject_has_ranges_and_the_lock_has_pins():
    """A library's requirements: lower bounds in pyproject (torch alone pinned: a looser torch pulls
    a CUDA build), exact versions only in requirements-lock.txt."""
    for req in _pyproject_requirements():
        ops = {spec.operator for spec in req.specifier}
        if canonicalize_name(req.name) == "torch":
            assert ops == {"=="}, req
        else:
            assert ">=" in ops and "==" not in ops, req


def test_lock_file_is_exactly_the_closure_of_pyprojects_pins():
    """requirements-lock.txt pins what pyproject pins (same versions), every requirement of a
    locked package, and nothing that no pin needs (a dropped dependency leaves no stale lines)."""
    import importlib.metadata as md

    roots = _pyproject_requirements()
    lock = {}
    for line in (REPO / "requirements-lock.txt").read_text().splitlines():
        name, version = line.split("==")
        lock[canonicalize_name(name)] = version
    for req in roots:
        locked = lock.get(canonicalize_name(req.name))
        assert locked and req.specifier.contains(locked), f"pyproject pins {req}, the lock {locked}"
    # walk (package, extra) pairs: orbax needs etils[epath], which brings packages etils alone does not
    seen, todo = set(), [(canonicalize_name(r.name), e) for r in roots for e in {"", *r.extras}]
    while todo:
        name, extra = todo.pop()
        if (name, extra) in seen:
            continue
        seen.add((name, extra))
        assert name in lock, f"{name} is required but not in requirements-lock.txt"
        assert md.version(name) == lock[name], f"{name}: installed {md.version(name)}, locked {lock[name]}"
        for text in md.requires(name) or []:
            req = Requirement(text)
            if req.marker is None or req.marker.evaluate({"extra": extra}):
                todo += [(canonicalize_name(req.name), e) for e in {"", *req.extras}]
    assert set(lock) - {name for name, _ in seen} == set(), "locked but required by nothing that pyproject pins"
