"""A fixed train-step case shared by the data-parallel tests (one device, 4 devices, 2 processes).

Not a test module: the worker scripts of tests/test_train.py import it.
"""

from __future__ import annotations

import numpy as np

HEIGHT, WIDTH, BATCH, REFS = 64, 64, 4, 2


def build_case(seed: int = 0) -> dict:
    """A deterministic batch: smooth random images, K, positive pseudo depth."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(0, 1, (BATCH, HEIGHT // 8, WIDTH // 8, 3)).astype(np.float32)
    tgt = np.repeat(np.repeat(base, 8, 1), 8, 2) + 0.05 * rng.standard_normal((BATCH, HEIGHT, WIDTH, 3))
    refs = np.stack([np.roll(tgt, s, axis=2) for s in (1, -1)], axis=1)
    K = np.tile(np.array([[50.0, 0, WIDTH / 2], [0, 50.0, HEIGHT / 2], [0, 0, 1]], np.float32), (BATCH, 1, 1))
    pseudo = rng.uniform(1.0, 5.0, (BATCH, HEIGHT, WIDTH, 1)).astype(np.float32)
    return {"tgt_img": np.clip(tgt, 0, 1).astype(np.float32), "ref_imgs": np.clip(refs, 0, 1).astype(np.float32),
            "K": K, "pseudo_depth": pseudo}


def _process_slice(case: dict, shard: tuple[int, int]) -> dict:
    """This process's part of the global batch; `shard` = (process index, process count)."""
    index, count = shard
    per = BATCH // count
    return {k: v[index * per:(index + 1) * per] for k, v in case.items()}


def run_one_step(case: dict, devices, shard: tuple[int, int] = (0, 1), float64: bool = False) -> list[float]:
    """One stage-1 step on a ("data",) mesh of `devices`; returns values sensitive to the whole
    global batch: loss terms, gradient norm and sums of the updated BatchNorm statistics.

    `shard` = (process index, process count): each process feeds its slice of the batch.
    `float64` runs the same step on float64 variables and batch (the caller enables
    jax_enable_x64 first). There, rounding is too small to move a value across a ReLU's or a
    bilinear sample's kink, so a sharded step and the 1-device step agree to about 1e-15. In
    float32 they can differ by more than 1e-5 in the gradient norm of this case: on 2026-12-17,
    after a change that only rounded PoseNet's small convs differently, the 1-device float32
    step's gradient norm was 2.5e-5 from the float64 value, the two-process one 3.6e-7.
    """
    import jax

    from borejax import losses, steps, train

    cfg = config()
    depth_net, pose_net, params, stats = train.init_depth_pose(cfg, 0, HEIGHT, WIDTH)
    if float64:
        params, stats = (jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), t) for t in (params, stats))
        case = {k: v.astype(np.float64) for k, v in case.items()}
    state = steps.TrainState.create(params, stats, train.make_optimizer(1e-4, cfg))
    step = train.ShardedStep(steps.make_depth_step(depth_net, pose_net, losses.LossWeights()), train.make_mesh(devices))
    local = _process_slice(case, shard)
    state, metrics = step(step.put_replicated(state), step.put_batch(local), jax.random.PRNGKey(1), None)
    metrics = train.to_host(metrics)
    stats_sums = [float(np.sum(np.asarray(x, np.float64))) for x in jax.tree_util.tree_leaves(
        train.to_host(state.batch_stats))]
    return [float(metrics[k]) for k in sorted(metrics)] + stats_sums


def run_reduction_step(case: dict, devices, shard: tuple[int, int] = (0, 1)) -> list[float]:
    """A float32 step through the same `ShardedStep` that compiles in about a second: the global
    batch's mean and mean square of every input, and a replicated state updated by them. It
    checks the float32 cross-process reductions that the (float64) train-step comparison does not
    run in float32. Returns the means, the mean squares (sorted by key) and the updated state."""
    import jax
    import jax.numpy as jnp

    from borejax import train

    keys = sorted(case)

    def step(state, batch, rng, teacher_vars):
        means = [jnp.mean(batch[k]) for k in keys]
        squares = [jnp.mean(jnp.square(batch[k])) for k in keys]
        return {"w": state["w"] * 0.5 + sum(means)}, {"means": jnp.stack(means), "squares": jnp.stack(squares)}

    sharded = train.ShardedStep(step, train.make_mesh(devices))
    local = _process_slice(case, shard)
    state = sharded.put_replicated({"w": np.ones((3,), np.float32)})
    state, out = sharded(state, sharded.put_batch(local), jax.random.PRNGKey(0), None)
    out, state = train.to_host(out), train.to_host(state)
    assert all(np.asarray(x).dtype == np.float32 for x in (out["means"], out["squares"], state["w"]))
    return [float(x) for x in np.concatenate([out["means"], out["squares"], state["w"]])]


def config():
    """The networks and optimizer of these steps: configs/smoke.py's (mpvit_micro, random
    initialisation, the fast CPU ops, Adam's default betas)."""
    from borejax.configs import smoke

    return smoke.get_config()
