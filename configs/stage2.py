"""Only the stage2 stage of the default synthetic run (same workdir as the full run).

    python -m borejax.train --config configs/stage2.py --workdir runs/default

Equivalent to the default config with --config.stage=stage2. Needs the teacher and stage1
results in the workdir (or model.teacher_checkpoint / model.init_depth + init_pose).
"""

from borejax.config import base_config


def get_config():
    c = base_config()
    c.stage = "stage2"
    return c
