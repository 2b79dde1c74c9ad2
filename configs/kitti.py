"""KITTI in SC-Depth's folder layout at 256x832, batch 4 (the paper's outdoor setting).

    python -m borejax.train --config configs/kitti.py --workdir runs/kitti \
        --config.data.root=/data/kitti_sc_depth

Validation depth is sparse lidar (png /256); metrics use the Garg crop capped at 80 m. Paper
(100 epochs, lr 1e-4, GPU): AbsRel 0.103, delta1 0.889 on the Eigen split. Needs a GPU.
A KITTI user without segmentation labels passes a converted teacher with
--config.model.teacher_checkpoint=DIR (tools/convert_checkpoint.py).
"""

from borejax.config import base_config


def get_config():
    c = base_config()
    c.data.kind = "folder"
    c.data.height = 256
    c.data.width = 832
    c.data.val_protocol = "kitti"
    c.data.num_workers = 4
    c.data.val_max_batches = 1000
    c.batch_size = 4
    c.model.num_classes = 19  # Cityscapes-style classes
    c.teacher.update(epochs=20, steps_per_epoch=0, lr=1e-4)
    c.stage1.update(epochs=100, steps_per_epoch=0)
    c.stage2.update(epochs=100, steps_per_epoch=0)
    c.log_every = 50
    c.checkpoint_every = 1000
    return c
