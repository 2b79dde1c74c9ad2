"""Loss benchmark: forward + backward time of the full stage-2 training loss (jit, CPU) at
256x320, batch 4, 2 reference frames — the losses only; the networks are replaced by random
inputs of the shapes they produce (depths, poses, MPViT-tiny features, teacher features).

Two configurations are timed: the paper's stage-2 objective (view reconstruction + geometric
consistency + boundary alignment + semantic loss) and the same with all of SC-DepthV3's optional
terms switched on (smoothness, normal L1, mask ranking, normal ranking).

Used by the `tools/bench.py` dispatcher: `run(args)` returns a list of row dicts. `args` may be a
namespace carrying `quick` (bool: a small input and few iterations, only to check that the code
runs) or a bool itself; anything missing takes the defaults below. Example:

    .venv/bin/python tools/benchlib/losses.py --quick
"""

from __future__ import annotations

import pathlib
import statistics
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

HEIGHT, WIDTH, BATCH, NUM_REFS = 256, 320, 4, 2
FEATURE_CHANNELS = (64, 96, 176, 216, 216)  # MPViT-tiny, strides 2..32


def _inputs(batch: int, height: int, width: int, seed: int = 0):
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(seed)

    def arr(x):
        return jnp.asarray(x, jnp.float32)

    tgt_img = arr(rng.uniform(0, 1, (batch, height, width, 3)))
    ref_imgs = [arr(np.clip(np.asarray(tgt_img) + rng.normal(0, 0.05, tgt_img.shape), 0, 1)) for _ in range(NUM_REFS)]
    depth = arr(rng.uniform(1, 10, (batch, height, width, 1)))
    ref_depths = [arr(np.asarray(depth) * rng.uniform(0.95, 1.05, depth.shape)) for _ in range(NUM_REFS)]
    poses = [arr(rng.normal(0, 0.01, (batch, 6))) for _ in range(NUM_REFS)]
    poses_inv = [arr(rng.normal(0, 0.01, (batch, 6))) for _ in range(NUM_REFS)]
    f = 0.8 * width
    K = arr(np.tile([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], (batch, 1, 1)))
    pseudo = arr(np.asarray(depth) * rng.uniform(0.9, 1.1, depth.shape))
    feats = [arr(rng.normal(size=(batch, height // 2 ** (i + 1), width // 2 ** (i + 1), c)))
             for i, c in enumerate(FEATURE_CHANNELS)]  # fmt: skip
    teacher = [arr(rng.normal(size=x.shape)) for x in feats]
    return dict(tgt_img=tgt_img, ref_imgs=ref_imgs, depth=depth, ref_depths=ref_depths, poses=poses,
                poses_inv=poses_inv, K=K, pseudo=pseudo, feats=feats, teacher=teacher)  # fmt: skip


def _time_config(name: str, weights, x: dict, iters: int, warmup: int, shape: str) -> dict:
    import jax

    from borejax import losses

    def loss_fn(depth, ref_depths, poses, poses_inv, feats, tgt_img, ref_imgs, K, pseudo, teacher, key):
        loss, _ = losses.total_loss(
            tgt_img, ref_imgs, depth, ref_depths, poses, poses_inv, K, pseudo_depth=pseudo,
            feats=feats, teacher_feats=teacher, weights=weights, rng=key,
        )  # fmt: skip
        return loss

    # Gradients for everything the networks would produce.
    step = jax.jit(jax.value_and_grad(loss_fn, argnums=(0, 1, 2, 3, 4)))
    args = (x["depth"], x["ref_depths"], x["poses"], x["poses_inv"], x["feats"], x["tgt_img"], x["ref_imgs"],
            x["K"], x["pseudo"], x["teacher"])  # fmt: skip
    t0 = time.perf_counter()
    jax.block_until_ready(step(*args, jax.random.key(0)))
    compile_s = time.perf_counter() - t0
    for i in range(warmup):
        jax.block_until_ready(step(*args, jax.random.key(i + 1)))
    times = []
    for i in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(step(*args, jax.random.key(100 + i)))
        times.append(time.perf_counter() - t0)
    return {
        "benchmark": f"losses.{name}",
        "config": f"{shape} refs {NUM_REFS}, forward+backward, jit, {jax.devices()[0].platform}",
        "value": round(1000 * statistics.median(times), 2),
        "unit": "ms/step (median)",
        "min_ms": round(1000 * min(times), 2),
        "compile_s": round(compile_s, 2),
        "iters": iters,
    }


def run(args=None) -> list[dict]:
    from borejax import losses

    quick = bool(args) if isinstance(args, bool) else bool(getattr(args, "quick", False))
    batch, height, width = (1, 64, 96) if quick else (BATCH, HEIGHT, WIDTH)
    iters, warmup = (2, 1) if quick else (20, 3)
    x = _inputs(batch, height, width)
    shape = f"{height}x{width} batch {batch}"
    configs = {
        "stage2_paper": losses.LossWeights(),
        "stage2_all_terms": losses.LossWeights(smooth=0.1, normal_l1=0.1, mask_rank=0.1, normal_rank=0.1),
    }
    return [_time_config(name, w, x, iters, warmup, shape) for name, w in configs.items()]


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(
        description="Time forward+backward of the stage-2 training loss (jit, CPU) at 256x320, batch 4, "
        "2 references; prints one row per loss configuration. Reads and writes no files."
    )
    p.add_argument("--quick", action="store_true", help="small input, 2 iterations: only checks that it runs")
    for row in run(p.parse_args()):
        print(row)
