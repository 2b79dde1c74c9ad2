"""JAX's persistent compilation cache for borejax's commands.

Compiling the networks is most of a short command's time (train's steps, infer's and evaluate's
forward pass); with the cache a repeated or resumed command loads the compiled programs instead.
The cache lives in BOREJAX_JAX_CACHE, default ~/.cache/borejax/jax, and may be deleted at any time.
"""

from __future__ import annotations

import os
import pathlib


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path:
    """Points JAX's persistent cache at `path` (or BOREJAX_JAX_CACHE, or the default) and returns it."""
    import jax

    cache = pathlib.Path(path or os.environ.get("BOREJAX_JAX_CACHE",
                                                pathlib.Path.home() / ".cache" / "borejax" / "jax"))
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    # Programs that compile in under a second are cheaper to compile again than to store.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache
