"""NYUv2 in SC-Depth's folder layout at 256x320, batch 8 (the paper's indoor setting).

    python -m borejax.train --config configs/nyu.py --workdir runs/nyu \
        --config.data.root=/data/nyu_sc_depth

`data.root` holds `training/<scene>/` with `cam.txt`, the pseudo-depth folder and `depth/`
(png /5000) for validation scenes, `train.txt` / `val.txt`. Paper (100 epochs, lr 1e-4, GPU):
AbsRel 0.101, delta1 0.883 on the NYUv2 test set. Needs a GPU for that schedule.
"""

from borejax.config import paper_config


def get_config():
    return paper_config(height=256, width=320, batch_size=8, val_protocol="nyu",
                        num_classes=41)  # NYUv2 40-class labels plus "unlabelled"
