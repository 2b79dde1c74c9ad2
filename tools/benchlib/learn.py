"""Section `learn`: how far DepthNet gets in a fixed number of steps when it is *given* the answer.

DepthNet alone (from random initialisation, BatchNorm in training mode) is fitted to the true
depth of the training scenes with a scale-invariant L1 loss on log depth, Adam, batch 4, random
horizontal flips. Every `--eval-every` steps the median-scaled AbsRel on the held-out scenes
(the dataset's validation scenes and its `testing/` scenes) is printed next to the untrained
network's and a constant prediction's. No training signal is better than the answer, so the
curve shows what this many steps can teach the network on this data (self-supervised training
sees only photometric warping and pseudo depth up to an affine map).

  python tools/bench.py learn                          # built-in synthetic data, 96x128, 300 steps
  python tools/bench.py learn --data DIR --steps 1000  # another dataset in SC-Depth layout with depth/
"""

from __future__ import annotations

import argparse
import time

DESCRIPTION = ("learnability bound: DepthNet fitted to true depth (scale-invariant log L1) for N steps, "
               "held-out AbsRel against the untrained network and a constant prediction")
COLUMNS = [
    ("step", "step"),
    ("train_loss", "train loss (last interval)"),
    ("val_abs_rel", "val AbsRel"),
    ("test_abs_rel", "test AbsRel"),
    ("elapsed_s", "elapsed s"),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default=None, help="dataset root in SC-Depth layout with depth/ "
                        "(default: the built-in synthetic dataset, rendered on first use)")
    parser.add_argument("--size", default="96x128", help="network input HxW, multiples of 32 (default: 96x128)")
    parser.add_argument("--steps", type=int, default=300, help="training steps (default: 300; --quick: 4)")
    parser.add_argument("--eval-every", type=int, default=100, help="steps between evaluations (default: 100; --quick: 2)")
    parser.add_argument("--batch", type=int, default=4, help="batch size (default: 4)")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default: 1e-3)")
    parser.add_argument("--seed", type=int, default=0, help="initialisation and sampling seed (default: 0)")


def _load_training_frames(root, height: int, width: int):
    """Every training frame at network size: images (N,H,W,3) in [0,1], depth (N,H,W,1) metres."""
    import numpy as np

    from borejax.data import folders, transforms

    items = folders.validation_items(root, split="train")  # frames of train.txt with their depth/ GT
    imgs, depths = [], []
    for item in items:
        data = item.load()
        imgs.append(transforms.resize(data["img"], height, width).astype(np.float32) / np.float32(255.0))
        depths.append(transforms.resize(data["depth"].astype(np.float32), height, width, nearest=True))
    return np.stack(imgs), np.stack(depths)[..., None]


def _constant_abs_rel(batches, dataset: str) -> float:
    """Mean AbsRel of predicting one constant per image (median scaling makes its value irrelevant)."""
    import numpy as np

    from borejax import metrics

    return float(np.mean([metrics.depth_errors(gt[None], np.ones_like(gt)[None], dataset)["abs_rel"]
                          for batch in batches for gt in batch["depth"]]))


def run(args: argparse.Namespace) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from borejax.data import pipeline
    from borejax.data.synthetic import ensure_default_dataset
    from borejax.evaluate import evaluate_depth
    from borejax import input_size, ops
    from borejax.models import DepthNet, init_variables, normalize_image

    try:
        height, width = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise SystemExit(f"bench learn: --size {args.size!r} is not HxW, e.g. 96x128") from None
    if not (input_size.is_valid(height) and input_size.is_valid(width)):
        raise SystemExit(f"bench learn: --size {args.size} must be multiples of 32")
    steps = 4 if args.quick else args.steps
    every = 2 if args.quick else args.eval_every
    limit = 8 if args.quick else None
    root = args.data or ensure_default_dataset(progress=False)
    dataset = "synthetic"

    imgs, depths = _load_training_frames(root, height, width)
    net = DepthNet(ops=ops.for_backend())
    variables = init_variables(net, args.seed, jax.ShapeDtypeStruct((1, height, width, 3), jnp.float32), train=False)
    tx = optax.adam(args.lr)

    def si_log_l1(depth, gt):
        # log-depth residual minus its per-image mean over valid pixels: median-scaled AbsRel's analogue
        valid = gt > 0.1
        r = jnp.where(valid, jnp.log(depth) - jnp.log(jnp.maximum(gt, 0.1)), 0.0)
        n = jnp.maximum(valid.sum((1, 2, 3), keepdims=True), 1)
        r = r - r.sum((1, 2, 3), keepdims=True) / n
        return jnp.sum(jnp.abs(r) * valid) / jnp.maximum(valid.sum(), 1)

    @jax.jit
    def step(params, stats, opt_state, img, gt):
        def loss_fn(p):
            depth, updates = net.apply({"params": p, "batch_stats": stats}, normalize_image(img), train=True,
                                       mutable=["batch_stats"])
            return si_log_l1(depth, gt), updates["batch_stats"]

        (loss, new_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), new_stats, opt_state, loss

    # the held-out sets are small: read them once, not at every evaluation
    held_out_sets = {split: list(pipeline.eval_batches(root, split, height=height, width=width, batch_size=4,
                                                       limit=limit)) for split in ("val", "test")}

    def held_out(params, stats) -> dict:
        return {f"{split}_abs_rel": evaluate_depth({"params": params, "batch_stats": stats}, net, batches, dataset,
                                                   dbe=False)["abs_rel"]
                for split, batches in held_out_sets.items()}

    params, stats = variables["params"], variables["batch_stats"]
    opt_state = tx.init(params)
    rows = [{"step": 0, "train_loss": None, **held_out(params, stats), "elapsed_s": 0.0}]
    rng = np.random.default_rng(args.seed)
    start, losses, compile_s = time.perf_counter(), [], None
    for i in range(1, steps + 1):
        idx = rng.choice(len(imgs), args.batch, replace=False)
        img, gt = imgs[idx], depths[idx]
        if rng.random() < 0.5:
            img, gt = img[:, :, ::-1], gt[:, :, ::-1]
        params, stats, opt_state, loss = step(params, stats, opt_state, jnp.asarray(np.ascontiguousarray(img)),
                                              jnp.asarray(np.ascontiguousarray(gt)))
        losses.append(float(loss))
        if compile_s is None:
            compile_s = time.perf_counter() - start
            start = time.perf_counter()
        if i % every == 0 or i == steps:
            rows.append({"step": i, "train_loss": float(np.mean(losses)), **held_out(params, stats),
                         "elapsed_s": time.perf_counter() - start})
            losses = []
    constant = {split: _constant_abs_rel(batches, dataset) for split, batches in held_out_sets.items()}
    rows.append({"step": "constant", "train_loss": None, "val_abs_rel": constant["val"],
                 "test_abs_rel": constant["test"], "elapsed_s": None})
    return {
        "rows": rows,
        "columns": COLUMNS,
        "notes": [
            f"data {root}: {len(imgs)} training frames; input {height}x{width}, batch {args.batch}, Adam lr {args.lr}",
            f"first step (compile) {compile_s:.1f} s; 'elapsed s' counts from the second step and includes evaluation",
            "step 0 is the untrained network; AbsRel: median-scaled, no crop (borejax.evaluate.evaluate_depth, protocol 'synthetic'); "
            "'constant' predicts one value per image",
        ],
    }
