"""Default: all three stages on the built-in synthetic video dataset, sized for a 2-core CPU.

    python -m borejax.train                      # same as --config configs/default.py

Generates the synthetic dataset on first use (100 training rooms, 8 validation rooms of 10
frames; under a minute), then trains the semantic teacher, stage 1 and stage 2 at 96x128,
batch 4, in about 10 minutes on 2 CPU cores. Target: best validation AbsRel <= 0.15 on held-out
synthetic scenes, 2x below the untrained network. Measured (BENCHMARKS.md, 2026-12-21): 0.1712
against 0.2093 untrained and 0.1921 for a constant prediction, so the target is not reached yet.
"""

from borejax.config import base_config


def get_config():
    c = base_config()
    return c
