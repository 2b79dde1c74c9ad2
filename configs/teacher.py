"""Only the teacher stage of the default synthetic run (same workdir as the full run).

    python -m borejax.train --config configs/teacher.py --workdir runs/default

Equivalent to the default config with --config.stage=teacher. 
"""

from borejax.config import base_config


def get_config():
    c = base_config()
    c.stage = "teacher"
    return c
