"""The dataset a training run reads: where it is, and whether it has what the run's stages need.

Errors name the folder and say what to do (data from a video has neither segmentation labels
nor GT depth).
"""

from __future__ import annotations

import pathlib

import ml_collections

from borejax.data import DataError


def dataset_root(config: ml_collections.ConfigDict) -> pathlib.Path:
    """The dataset folder of `config.data`: the synthetic set (rendered on first use) or a folder."""
    if config.data.kind == "synthetic":
        import hashlib

        from borejax.data import synthetic
        synth = synthetic.SyntheticConfig(**dict(config.data.synthetic))
        root = pathlib.Path(config.data.root).expanduser() if config.data.root else synthetic.default_cache_dir()
        if synth != synthetic.BUILTIN:
            # Non-default sizes (e.g. the smoke config) live beside the default set, never over it.
            root = root.with_name(f"{root.name}-{hashlib.sha1(synth.to_json().encode()).hexdigest()[:10]}")
        return synthetic.ensure_default_dataset(root, config=synth)
    if config.data.kind == "folder":
        if not config.data.root:
            raise DataError("config.data.root is empty: set --config.data.root=/path/to/sc_depth_layout")
        root = pathlib.Path(config.data.root).expanduser()
        if not root.is_dir():
            raise DataError(f"config.data.root={root} is not a directory")
        return root
    raise DataError(f"config.data.kind={config.data.kind!r}: expected 'synthetic' or 'folder'")


def check_dataset(config, root: pathlib.Path, stages: list, workdir: pathlib.Path) -> None:
    """Before anything trains: the folders that the run's stages (`borejax.train.Stage` records)
    need: segmentation labels for an unfinished teacher stage, GT depth for depth validation."""
    from borejax.data import folders

    if any(not s.depth and not (workdir / s.name / "done.json").exists() for s in stages):
        for name in folders.read_scene_list(root, "train"):
            if not (root / "training" / name / folders.LABEL_DIR).is_dir():
                raise DataError(
                    f"{root / 'training' / name / folders.LABEL_DIR}: no segmentation labels, which the teacher "
                    f"stage trains on. Without labels, give a trained teacher "
                    f"(--config.model.teacher_checkpoint=DIR, e.g. the official MPViT-tiny UperNet converted "
                    f"with tools/convert_checkpoint.py --model segnet_encoder) or train stage 1 only "
                    f"(--config.stage=stage1, no L_sem)")
    if config.data.val_mode == "depth" and any(s.depth for s in stages):
        for name in folders.read_scene_list(root, "val"):
            if not (root / "training" / name / folders.DEPTH_DIR).is_dir():
                raise DataError(
                    f"{root / 'training' / name / folders.DEPTH_DIR}: no GT depth for validation "
                    f"(data.val_mode='depth'). Without GT depth, select the best epoch by the photometric "
                    f"loss on the validation scenes: --config.data.val_mode=photo")
