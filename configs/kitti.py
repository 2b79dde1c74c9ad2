"""KITTI in SC-Depth's folder layout at 256x832, batch 4: configs/nyu.py's schedule, outdoors.

    python -m borejax.train --config configs/kitti.py --workdir runs/kitti \\
        --config.data.root=/data/kitti_sc_depth

Validation depth is sparse lidar (png /256); metrics use the Garg crop capped at 80 m. Needs a
GPU. What it should reach: the paper's KITTI (Eigen split) row of its self-supervised results
table; no run of this config is recorded in BENCHMARKS.md yet. Without segmentation labels, pass
a converted teacher with --config.model.teacher_checkpoint=DIR (tools/convert_checkpoint.py
--model segnet_encoder); the teacher stage is then skipped.
"""

from borejax.configs import nyu


def get_config():
    c = nyu.get_config()
    c.batch_size = 4
    c.data.height, c.data.width = 256, 832
    c.data.val_protocol = "kitti"
    c.model.num_classes = 19  # Cityscapes-style classes
    return c
