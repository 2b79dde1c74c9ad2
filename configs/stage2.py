"""The default run's stage 2 alone (same workdir as the full run).

    python -m borejax.train --config configs/stage2.py --workdir runs/default

The same as --config.stage=stage2: stage 1's objective plus ε·L_sem against the frozen teacher,
starting from WORKDIR/stage1/best. Needs the teacher and stage-1 results in the workdir (or
model.teacher_checkpoint and model.init_depth + init_pose); it reaches stage 2's row of the default
run in BENCHMARKS.md.
"""

from borejax.configs import default


def get_config():
    c = default.get_config()
    c.stage = "stage2"
    return c
