"""Smoke: every stage for a few steps at 64x96 with a reduced MPViT, on a tiny synthetic set.

    python -m borejax.train --config configs/smoke.py --workdir /tmp/borejax_smoke

Used by the tests. It reaches the end of every stage (train, validate, checkpoint, export) in a
few minutes on 2 cores, most of it compiling the three train steps; its numbers are meaningless.
"""

from borejax.configs import default


def get_config():
    c = default.get_config()
    c.batch_size = 2
    c.log_every = 1
    c.checkpoint_every = 1
    c.data.height, c.data.width = 64, 96
    c.data.num_workers = 0
    c.data.synthetic.update(scenes=2, val_scenes=1, test_scenes=1, frames=8, test_frames=4, height=64, width=96)
    c.data.val_max_batches = 1
    c.data.val_batch_size = 2
    c.data.num_val_images = 2
    # "mpvit_micro" (borejax.models.mpvit) compiles in seconds; the published sizes have model tests.
    c.model.encoder = c.model.teacher_encoder = "mpvit_micro"
    c.teacher.update(epochs=1, steps_per_epoch=2)
    c.stage1.update(epochs=2, steps_per_epoch=2)
    c.stage2.update(epochs=1, steps_per_epoch=2)
    return c
