"""borejax: BoRe-Depth in JAX/Flax.

Importing it changes nothing in the process (environment, JAX options, allocator); the
command-line programs choose their CPU defaults themselves (`borejax.runtime`).
"""

__version__ = "0.1.0"
