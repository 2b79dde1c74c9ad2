"""borejax.runtime: importing borejax changes nothing; the programs' CPU defaults (XLA flags,
compilation cache), where they apply and how the user's own settings win; the multi-host launch
detection (SLURM, Open MPI, BOREJAX_*), without a cluster."""

import json
import os
import subprocess
import sys

import pytest

from borejax import runtime

YNN, SCHED = runtime.XLA_CPU_DEFAULTS
JAXLIB = "0.10.2"

# Some dependencies set variables of their own on import (flax and orbax TF_CPP_MIN_LOG_LEVEL,
# tensorboardX CRC32C_SW_MODE): they are imported first, so what is compared is borejax's part.
IMPORTS = """
import json, os, sys
flags = os.environ.get("XLA_FLAGS")
import jax, flax, optax, orbax.checkpoint, tensorboardX, ml_collections, jax2onnx
before = dict(os.environ)
cache = jax.config.jax_compilation_cache_dir
import borejax, borejax.models, borejax.train, borejax.infer, borejax.evaluate, borejax.steps, borejax.losses
import borejax.export, borejax.data, borejax.cli, borejax.runtime, borejax.tools.export_onnx
changed = sorted(k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k))
print(json.dumps([changed, os.environ.get("XLA_FLAGS") == flags, jax.config.jax_compilation_cache_dir == cache,
                  jax.config.jax_enable_x64]))
"""


def test_importing_borejax_changes_nothing():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    out = subprocess.run([sys.executable, "-c", IMPORTS], env=env, capture_output=True, text=True, check=True)
    changed, same_flags, same_cache, x64 = json.loads(out.stdout.strip().splitlines()[-1])
    assert changed == [] and same_flags and same_cache and x64 is False


@pytest.mark.parametrize("env,expected", [
    ({}, f"{YNN} {SCHED}"),
    ({"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}, f"--xla_force_host_platform_device_count=4 {YNN} {SCHED}"),
    # The user's own value of a flag is kept as it is; the other default is still added.
    ({"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=individual_dot"},
     f"--xla_cpu_experimental_ynn_fusion_type=individual_dot {SCHED}"),
    ({"XLA_FLAGS": f"{SCHED.split('=')[0]}=false"}, f"{SCHED.split('=')[0]}=false {YNN}"),
    ({"XLA_FLAGS": f"{YNN} {SCHED}"}, None),  # both named: nothing to add
    ({"BOREJAX_XLA_DEFAULTS": "0"}, None),
])
def test_xla_cpu_flags(env, expected):
    value, added = runtime.xla_cpu_flags(env, jaxlib=JAXLIB)
    assert value == expected and bool(added) == (expected is not None)


def test_xla_cpu_flags_only_for_the_jaxlib_they_were_measured_with():
    # XLA exits at start-up on a flag it does not know; the YNN one is experimental.
    assert runtime.xla_cpu_flags({}, jaxlib="0.11.0") == (None, [])
    assert runtime.xla_cpu_flags({}, jaxlib="0.10.7")[0] == f"{YNN} {SCHED}"


def test_accelerator_host():
    assert runtime.accelerator_host({}, plugins=[]) is None
    assert "xla_cuda12" in runtime.accelerator_host({}, plugins=["xla_cuda12"])
    assert runtime.accelerator_host({"JAX_PLATFORMS": "cpu"}, plugins=["xla_cuda12"]) is None  # the user decides
    assert runtime.accelerator_host({"JAX_PLATFORMS": "cuda,cpu"}, plugins=[]) == "JAX_PLATFORMS=cuda,cpu"
    assert runtime.accelerator_host({"JAX_PLATFORMS": "tpu"}, plugins=[]) == "JAX_PLATFORMS=tpu"


def test_program_defaults_announce_and_respect_the_user(monkeypatch):
    lines = []
    monkeypatch.setattr(runtime, "_jaxlib_version", lambda: JAXLIB)
    monkeypatch.setattr(runtime, "_installed_jax_plugins", lambda: [])
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    runtime.program_defaults(environ=env, say=lines.append)
    assert env["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {YNN} {SCHED}"
    assert len(lines) == 1 and "BOREJAX_XLA_DEFAULTS=0" in lines[0] and YNN in lines[0]
    # The allocator line names its switches (the restart itself only runs on os.environ).
    lines.clear()
    env = {"BOREJAX_XLA_DEFAULTS": "0"}
    runtime.program_defaults(allocator=True, environ=env, say=lines.append)
    assert "XLA_FLAGS" not in env and len(lines) == 1 and "BOREJAX_JEMALLOC=0" in lines[0]
    # On an accelerator host nothing is applied, and the line says why and how to force it.
    monkeypatch.setattr(runtime, "_installed_jax_plugins", lambda: ["xla_cuda12"])
    lines.clear()
    env = {}
    runtime.program_defaults(allocator=True, environ=env, say=lines.append)
    assert env == {} and len(lines) == 1 and "xla_cuda12" in lines[0] and "JAX_PLATFORMS=cpu" in lines[0]


def test_compilation_cache_dir(tmp_path):
    assert runtime.compilation_cache_dir({"HOME": "/h"}) is not None
    assert runtime.compilation_cache_dir({runtime.CACHE_VAR: str(tmp_path)}) == tmp_path
    assert runtime.compilation_cache_dir({runtime.CACHE_VAR: "0"}) is None
    # JAX reads the user's own JAX_COMPILATION_CACHE_DIR itself: borejax leaves it.
    assert runtime.compilation_cache_dir({"JAX_COMPILATION_CACHE_DIR": str(tmp_path)}) is None


def test_the_command_line_announces_its_defaults(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    env.update(BOREJAX_JAX_CACHE=str(tmp_path / "cache"), BOREJAX_JEMALLOC="0", BOREJAX_HUGEPAGES="0",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-m", "borejax.train", "--config", "smoke", "--help"], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    notes = [line for line in proc.stderr.splitlines() if line.startswith("borejax: ")]
    assert any("XLA_FLAGS +=" in n for n in notes) and any(n.startswith("borejax: malloc: glibc") for n in notes), notes
    assert "data.height = 64" in proc.stdout  # the shipped smoke config, named without a path


@pytest.mark.parametrize("env,launch", [
    ({}, None),
    ({"SLURM_JOB_ID": "7", "SLURM_PROCID": "0", "SLURM_NTASKS": "1"}, None),  # one task: a laptop-sized job
    ({"SLURM_JOB_ID": "7"}, None),  # an salloc shell, not a task of srun
    ({"SLURM_JOB_ID": "7", "SLURM_PROCID": "1", "SLURM_NTASKS": "4"}, "slurm"),
    ({"SLURM_JOB_ID": "7", "SLURM_PROCID": "1", "SLURM_NTASKS": "1", "SLURM_STEP_NUM_TASKS": "2"}, "slurm"),
    ({"OMPI_COMM_WORLD_RANK": "0", "OMPI_COMM_WORLD_SIZE": "1"}, None),
    ({"OMPI_COMM_WORLD_RANK": "1", "OMPI_COMM_WORLD_SIZE": "2"}, "openmpi"),
    ({"BOREJAX_COORDINATOR": "h:1234", "SLURM_JOB_ID": "7", "SLURM_PROCID": "1", "SLURM_NTASKS": "4"}, "borejax"),
])
def test_distributed_launch(env, launch):
    assert runtime.distributed_launch(env) == launch


def test_distributed_initialize_is_called_as_jax_documents():
    from borejax import train

    calls = []
    record = lambda **kw: calls.append(kw)  # noqa: E731
    assert train.maybe_initialize_distributed({}, record) is None and calls == []
    slurm = {"SLURM_JOB_ID": "7", "SLURM_PROCID": "1", "SLURM_NTASKS": "2"}
    assert train.maybe_initialize_distributed(slurm, record) == "slurm" and calls == [{}]  # JAX detects the rest
    calls.clear()
    ours = {"BOREJAX_COORDINATOR": "h:1234", "BOREJAX_NUM_PROCESSES": "2", "BOREJAX_PROCESS_ID": "1"}
    assert train.maybe_initialize_distributed(ours, record) == "borejax"
    assert calls == [{"coordinator_address": "h:1234", "num_processes": 2, "process_id": 1}]
