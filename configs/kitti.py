"""KITTI in SC-Depth's folder layout at 256x832, batch 4 (the paper's outdoor setting).

    python -m borejax.train --config configs/kitti.py --workdir runs/kitti \
        --config.data.root=/data/kitti_sc_depth

Validation depth is sparse lidar (png /256); metrics use the Garg crop capped at 80 m. Paper
(100 epochs, lr 1e-4, GPU): AbsRel 0.103, delta1 0.889 on the Eigen split. Needs a GPU.
A KITTI user without segmentation labels passes a converted teacher with
--config.model.teacher_checkpoint=DIR (tools/convert_checkpoint.py --model segnet_encoder); the
teacher stage is then skipped.
"""

from borejax.config import paper_config


def get_config():
    return paper_config(height=256, width=832, batch_size=4, val_protocol="kitti",
                        num_classes=19)  # Cityscapes-style classes
