"""tools/benchlib/torch_step.py: `bench.py torch --torch-malloc` runs PyTorch's subprocess under
the malloc it names, and the row's label (hostmem.allocator in that process) says which."""

import os
import pathlib
import subprocess
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tools"))
from benchlib import torch_step  # noqa: E402

from borejax import hostmem  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
SHOW = "from borejax import hostmem; print(hostmem.allocator())"


def test_environments_preload_jemalloc_or_drop_it(tmp_path):
    lib = str(tmp_path / "libjemalloc.so.2")
    # As a parent already restarted under jemalloc sees it, with a user's glibc tunable beside it.
    parent = {"A": "1", "LD_PRELOAD": lib, "MALLOC_CONF": hostmem.JEMALLOC_CONF, "GLIBC_TUNABLES": "glibc.x=1"}
    envs = torch_step.malloc_environments(parent, jemalloc=lib)
    assert envs["glibc"] == {"A": "1", "GLIBC_TUNABLES": "glibc.x=1"}
    assert envs["jemalloc"] == parent
    # From a glibc parent: jemalloc preloaded, glibc's preloads nothing.
    envs = torch_step.malloc_environments({"A": "1"}, jemalloc=lib)
    assert envs["jemalloc"] == {"A": "1", "LD_PRELOAD": lib, "MALLOC_CONF": hostmem.JEMALLOC_CONF}
    assert envs["glibc"] == {"A": "1"}
    # A user's own preload: borejax would not restart, so neither does the "jemalloc" row.
    envs = torch_step.malloc_environments({"A": "1", "LD_PRELOAD": "libx.so"}, jemalloc=lib)
    assert envs["jemalloc"] == {"A": "1", "LD_PRELOAD": "libx.so"} and envs["glibc"] == {"A": "1"}


def test_each_environment_runs_the_malloc_it_is_named_for():
    environ = {k: v for k, v in os.environ.items() if k != hostmem.JEMALLOC_VAR}  # conftest's "0" off
    lib = hostmem.find_jemalloc(environ)
    if lib is None:
        pytest.skip("no libjemalloc.so.2 on this system (.ci/run installs it)")
    environ["PYTHONPATH"] = str(REPO) + os.pathsep + environ.get("PYTHONPATH", "")
    envs = torch_step.malloc_environments(environ)
    seen = {name: subprocess.run([sys.executable, "-c", SHOW], env=env, capture_output=True, text=True,
                                 check=True).stdout.strip() for name, env in envs.items()}
    assert seen["jemalloc"] == "jemalloc"
    assert seen["glibc"].startswith("glibc")
