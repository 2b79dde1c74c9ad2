"""Default: all three stages on the built-in synthetic video dataset, sized for a 2-core CPU.

    python -m borejax.train                      # same as --config configs/default.py

Generates the synthetic dataset on first use, then trains the semantic teacher, stage 1 and
stage 2 at 96x128, batch 4. Expected: best validation AbsRel <= 0.15 on held-out synthetic
scenes (median-scaled), at least 2x below the untrained network, in <= 20 minutes on 2 cores
(see BENCHMARKS.md for the measured run).
"""

from borejax.config import base_config


def get_config():
    c = base_config()
    return c
