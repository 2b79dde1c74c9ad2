"""The default run's teacher stage alone (same workdir as the full run).

    python -m borejax.train --config configs/teacher.py --workdir runs/default

The same as --config.stage=teacher: it reaches the trained semantic teacher in WORKDIR/teacher/best,
which stage 2 reads.
"""

from borejax.configs import default


def get_config():
    c = default.get_config()
    c.stage = "teacher"
    return c
