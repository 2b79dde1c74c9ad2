"""Fast variable initialisation.

`module.init` under jit compiles one random-number program per parameter (about 600 for DepthNet)
and is slow on a CPU; run eagerly it is no faster. `init_variables` traces the module
once (`jax.eval_shape`) for the structure and fills it with numpy: the distributions that the layers
declare (`layers.KERNEL_INIT`: LeCun normal truncated at ±2σ; `layers.BIAS_INIT`: zeros; BatchNorm
scales 1, statistics 0 / 1; tests/test_models.py checks them against `module.init`), deterministic
in `seed`, not bit-identical to `module.init`.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import numpy as np
from flax import traverse_util

# std of a standard normal truncated to [-2, 2], which flax's variance_scaling divides by
_TRUNC_STD = 0.87962566103423978


def _fill(path: tuple[str, ...], shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    collection, leaf = path[0], path[-1]
    if collection == "batch_stats":
        if leaf in ("mean", "var"):
            return np.full(shape, 0.0 if leaf == "mean" else 1.0, np.float32)
    elif collection == "params":
        if leaf == "kernel":
            fan_in = int(np.prod(shape[:-1]))
            draws = rng.standard_normal(shape)
            while np.any(bad := np.abs(draws) > 2):  # resample outside [-2, 2]
                draws[bad] = rng.standard_normal(int(bad.sum()))
            return (draws * (np.sqrt(1.0 / fan_in) / _TRUNC_STD)).astype(np.float32)
        if leaf == "bias":
            return np.zeros(shape, np.float32)
        if leaf == "scale":
            return np.ones(shape, np.float32)
    raise ValueError(f"init_variables: no initialiser for variable {'/'.join(path)} {shape}")


def init_variables(module: nn.Module, seed: int, *args: Any, **kwargs: Any) -> dict:
    """Variables of `module` for inputs like `args` (arrays or jax.ShapeDtypeStruct): a fast stand-in
    for `module.init(jax.random.PRNGKey(seed), *args, **kwargs)`."""
    shapes = jax.eval_shape(lambda *a: module.init(jax.random.PRNGKey(0), *a, **kwargs), *args)
    rng = np.random.default_rng(seed)
    flat = traverse_util.flatten_dict(shapes)
    return traverse_util.unflatten_dict({k: _fill(k, tuple(v.shape), rng) for k, v in sorted(flat.items())})
