"""Validation during training: what picks a depth stage's best epoch.

`data.val_mode="depth"`: depth metrics (median-scaled) and DBE against the validation scenes' GT,
through the same `borejax.evaluate.evaluate_depth` as `python -m borejax.evaluate`.
`data.val_mode="photo"`: SC-Depth's photometric validation for data without GT depth, the mean
L_view of both networks over the validation scenes' frame windows. Lower is better in both.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from typing import Any

import jax
import numpy as np

from borejax import losses, steps
from borejax.parallel import to_host

# What each data.val_mode selects the best epoch by.
VAL_METRICS = {"depth": "abs_rel", "photo": "photo"}


def validate(depth_net, variables: Any, root: pathlib.Path, config, baseline: bool = False) -> tuple[dict, np.ndarray]:
    """Depth metrics and DBE on the validation scenes, and the depth of the first
    `num_val_images` frames for TensorBoard. With `baseline`, the values also hold `constant`: a
    constant prediction's metrics on the same frames."""
    from borejax.data import pipeline
    from borejax.evaluate import evaluate_depth
    from borejax.predict import depth_forward

    def batches():
        return pipeline.eval_batches(root, "val", height=config.data.height, width=config.data.width,
                                     batch_size=config.data.val_batch_size)

    result = evaluate_depth(variables, depth_net, batches(), config.data.val_protocol,
                            max_batches=config.data.val_max_batches or None, baseline=baseline)
    if not result.get("num_images"):
        raise ValueError(f"{root}: the validation split has no images (check training/val.txt)")
    first = next(batches())
    shown = np.asarray(depth_forward()(depth_net, variables, np.asarray(first["img"], np.float32)))
    values = {k: float(v) for k, v in result.items() if isinstance(v, (int, float))}
    if baseline:
        values["constant"] = result["constant"]
    return values, shown[: config.data.num_val_images, ..., 0]


def photo_val_loader(root: pathlib.Path, config):
    """The validation scenes' frame windows for `validate_photo` (no pseudo depth needed)."""
    from borejax.data import pipeline

    return pipeline.TrainLoader(root, split="val", height=config.data.height, width=config.data.width,
                                batch_size=1, seed=config.seed, frame_k=config.data.frame_k,
                                num_refs=config.data.num_refs, pseudo_dir=None, augment=False, num_workers=0)


def validate_photo(eval_fn, variables: Any, loader, config) -> tuple[dict, np.ndarray]:
    """The mean L_view of both networks (eval mode) over the validation frame windows
    (`photo_val_loader`), unaugmented, in file order. `eval_fn` is the jitted
    `steps.make_photo_eval` function; `variables` holds host copies of {"params", "batch_stats"}
    of both networks. Only whole batches are scored (one compile)."""
    b = min(config.data.val_batch_size, loader.num_samples)
    n_batches = loader.num_samples // b
    if config.data.val_max_batches:
        n_batches = min(n_batches, config.data.val_max_batches)
    total, shown = 0.0, None
    for i in range(n_batches):
        photo, depth = eval_fn(variables["params"], variables["batch_stats"],
                               loader.unaugmented_batch(range(i * b, (i + 1) * b)))
        total += float(photo)
        if shown is None:
            shown = np.asarray(depth)[: config.data.num_val_images, ..., 0]
    return {"photo": total / n_batches, "num_images": float(n_batches * b)}, shown


@functools.lru_cache(maxsize=4)
def _photo_eval_fn(depth_net, pose_net, weights: losses.LossWeights):
    return jax.jit(steps.make_photo_eval(depth_net, pose_net, weights))


def make_validator(config, root: pathlib.Path, nets: dict, weights: losses.LossWeights):
    """validator(state, baseline=False) -> (values, shown depth) for config.data.val_mode, from a
    depth stage's `TrainState` (process 0, host copies, outside the sharded mesh)."""
    if config.data.val_mode == "photo":
        # L_sem is no part of L_view: stage 2 reuses stage 1's compiled program.
        eval_fn = _photo_eval_fn(nets["depth"], nets["pose"], dataclasses.replace(weights, semantic=0.0))
        loader = photo_val_loader(root, config)  # once per stage: the scene lists and K files

        def validator(state, baseline: bool = False):
            del baseline  # a constant prediction needs GT depth
            variables = to_host({"params": state.params, "batch_stats": state.batch_stats})
            return validate_photo(eval_fn, variables, loader, config)
    else:
        def validator(state, baseline: bool = False):
            variables = to_host({"params": state.params["depth"], "batch_stats": state.batch_stats["depth"]})
            return validate(nets["depth"], variables, root, config, baseline=baseline)
    return validator
