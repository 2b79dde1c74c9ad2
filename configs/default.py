"""Default: all three stages on the built-in synthetic video dataset, sized for a 2-core CPU.

    python -m borejax.train                      # same as --config configs/default.py

Generates the synthetic dataset on first use, then trains the semantic teacher, stage 1 and
stage 2 at 96x128, batch 4, in about 11 minutes on 2 CPU cores. Target: best validation AbsRel
<= 0.15 on held-out synthetic scenes, 2x below the untrained network. Measured (BENCHMARKS.md):
0.2237 against 0.2414 untrained and 0.2276 for a constant prediction (10-11 minutes with a
cold compilation cache, 7 with a warm one; 2026-12-18), so the target is not reached yet.
"""

from borejax.config import base_config


def get_config():
    c = base_config()
    return c
