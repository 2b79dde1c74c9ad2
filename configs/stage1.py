"""The default run's stage 1 alone (same workdir as the full run).

    python -m borejax.train --config configs/stage1.py --workdir runs/default

The same as --config.stage=stage1: L_view + L_geo + L_bnd; it reaches stage 1's row of the default
run in BENCHMARKS.md, its best weights in WORKDIR/stage1/best and WORKDIR/export.
"""

from borejax.configs import default


def get_config():
    c = default.get_config()
    c.stage = "stage1"
    return c
