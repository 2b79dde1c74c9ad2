"""NYUv2 in SC-Depth's folder layout at 256x320, batch 8, the paper's schedule (indoor setting).

    python -m borejax.train --config configs/nyu.py --workdir runs/nyu \\
        --config.data.root=/data/nyu_sc_depth

`data.root` holds `training/<scene>/` with `cam.txt`, the pseudo-depth folder and `depth/`
(png /5000) for validation scenes, `train.txt` / `val.txt`. 100 epochs per stage at lr 1e-4 need
a GPU. What it should reach: the paper's NYUv2 row of its self-supervised results table; no run
of this config is recorded in BENCHMARKS.md yet.
"""

from borejax.configs import default


def get_config():
    c = default.get_config()
    c.batch_size = 8
    c.log_every = 50
    c.checkpoint_every = 1000
    c.data.kind = "folder"
    c.data.height, c.data.width = 256, 320
    c.data.num_workers = 4
    c.data.val_protocol = "nyu"
    c.model.num_classes = 41  # NYUv2 40-class labels plus "unlabelled"
    c.teacher.update(epochs=20, steps_per_epoch=0, lr=1e-4)
    c.stage1.update(epochs=100, steps_per_epoch=0, lr=1e-4)
    c.stage2.update(epochs=100, steps_per_epoch=0, lr=1e-4)
    return c
