"""Smoke: every stage for a few steps at 64x96 with a reduced MPViT. It trains, validates and
checkpoints in a few minutes on 2 cores, most of which is compiling the three train steps.

    python -m borejax.train --config configs/smoke.py --workdir /tmp/borejax_smoke

Used by the tests. Expected: finishes; numbers are meaningless (a handful of steps).
"""

from borejax.config import base_config


def get_config():
    c = base_config()
    c.data.height = 64
    c.data.width = 96
    c.data.num_workers = 0
    c.data.synthetic.update(scenes=2, val_scenes=1, test_scenes=1, frames=8, test_frames=4, height=64, width=96)
    c.data.val_max_batches = 1
    c.data.val_batch_size = 2
    c.data.num_val_images = 2
    # A reduced MPViT (borejax.models.mpvit "mpvit_micro") so that every step compiles in seconds;
    # the published sizes are covered by the model tests.
    c.model.encoder = "mpvit_micro"
    c.model.teacher_encoder = "mpvit_micro"
    c.batch_size = 2
    c.teacher.update(epochs=1, steps_per_epoch=2)
    c.stage1.update(epochs=2, steps_per_epoch=2)
    c.stage2.update(epochs=1, steps_per_epoch=2)
    c.log_every = 1
    c.checkpoint_every = 1
    return c
