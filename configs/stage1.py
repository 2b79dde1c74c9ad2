"""Only the stage1 stage of the default synthetic run (same workdir as the full run).

    python -m borejax.train --config configs/stage1.py --workdir runs/default

Equivalent to the default config with --config.stage=stage1. 
"""

from borejax.config import base_config


def get_config():
    c = base_config()
    c.stage = "stage1"
    return c
