"""Data parallel training: the processes, the ("data",) device mesh and the sharded step.

One jitted step with the state replicated and the batch split over every local device
(`jax.sharding`, no pmap); several processes through `jax.distributed` when the user launches them.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from borejax import runtime

PyTree = Any


def maybe_initialize_distributed(environ=None, initialize=None) -> str | None:
    """Multi-host: under SLURM (srun) or Open MPI (mpirun) with several processes JAX finds the
    cluster itself; elsewhere the user starts each process with BOREJAX_COORDINATOR (host:port),
    BOREJAX_NUM_PROCESSES and BOREJAX_PROCESS_ID. One process needs nothing. Returns the launcher
    (`runtime.distributed_launch`)."""
    environ = os.environ if environ is None else environ
    initialize = _initialize_distributed if initialize is None else initialize
    launch = runtime.distributed_launch(environ)
    if launch == "borejax":
        initialize(coordinator_address=environ["BOREJAX_COORDINATOR"],
                   num_processes=int(environ["BOREJAX_NUM_PROCESSES"]),
                   process_id=int(environ["BOREJAX_PROCESS_ID"]))
    elif launch is not None:
        initialize()
    return launch


def _initialize_distributed(**kwargs) -> None:
    # Cross-process collectives on CPU need gloo; the setting is ignored by other backends. (Asking
    # jax for its backend here would initialise it, which must not happen before initialize().)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)


def make_mesh(devices=None) -> jax.sharding.Mesh:
    return jax.sharding.Mesh(np.asarray(devices if devices is not None else jax.devices()), ("data",))


class ShardedStep:
    """Jits a step once with donated state, replicated params and a batch split over devices."""

    def __init__(self, step_fn, mesh: jax.sharding.Mesh):
        self.mesh = mesh
        self.replicated = NamedSharding(mesh, P())
        self.data = NamedSharding(mesh, P("data"))
        self._fn = jax.jit(step_fn, in_shardings=(self.replicated, self.data, self.replicated, self.replicated),
                           out_shardings=(self.replicated, self.replicated), donate_argnums=(0,))

    def put_batch(self, local_batch: dict) -> dict:
        """Per-process numpy batch -> global arrays sharded on the batch axis."""
        return {k: jax.make_array_from_process_local_data(self.data, np.asarray(v))
                for k, v in local_batch.items() if isinstance(v, np.ndarray)}

    def put_replicated(self, tree: PyTree) -> PyTree:
        return jax.device_put(tree, self.replicated)

    def __call__(self, state, batch, rng, teacher_vars):
        return self._fn(state, batch, rng, teacher_vars)

    def cache_size(self) -> int:
        return self._fn._cache_size()


def to_host(tree: PyTree) -> PyTree:
    """Replicated global arrays -> numpy; works with several processes, where a replicated
    array is not fully addressable and `jax.device_get` refuses it."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)
    return jax.tree_util.tree_map(one, tree)
