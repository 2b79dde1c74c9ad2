"""NYUv2 in SC-Depth's folder layout at 256x320, batch 8 (the paper's indoor setting).

    python -m borejax.train --config configs/nyu.py --workdir runs/nyu \
        --config.data.root=/data/nyu_sc_depth

`data.root` holds `training/<scene>/` with `cam.txt`, the pseudo-depth folder and `depth/`
(png /5000) for validation scenes, `train.txt` / `val.txt`. Paper (100 epochs, lr 1e-4, GPU):
AbsRel 0.101, delta1 0.883 on the NYUv2 test set. Needs a GPU for that schedule.
"""

from borejax.config import base_config


def get_config():
    c = base_config()
    c.data.kind = "folder"
    c.data.height = 256
    c.data.width = 320
    c.data.val_protocol = "nyu"
    c.data.num_workers = 4
    c.data.val_max_batches = 1000
    c.batch_size = 8
    c.model.num_classes = 41  # NYUv2 40-class labels plus "unlabelled"
    c.teacher.update(epochs=20, steps_per_epoch=0, lr=1e-4)
    c.stage1.update(epochs=100, steps_per_epoch=0)
    c.stage2.update(epochs=100, steps_per_epoch=0)
    c.log_every = 50
    c.checkpoint_every = 1000
    return c
