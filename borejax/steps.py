"""Pure training and evaluation steps: (state, batch, rng) -> (state, metrics), and the optimizer.

Nothing here touches the disk or the host; `borejax.train` jits these once, with the state
donated and the batch sharded over a ("data",) mesh of all devices.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from borejax import losses
from borejax.data import IGNORE_LABEL
from borejax.models import DepthNet, PoseNet, SegNet, normalize_image

PyTree = Any


class TrainState(struct.PyTreeNode):
    """Everything that changes during training; `tx` is static so the state stays a pytree."""

    step: jax.Array
    params: PyTree
    batch_stats: PyTree
    opt_state: PyTree
    tx: optax.GradientTransformation = struct.field(pytree_node=False)

    @classmethod
    def create(cls, params: PyTree, batch_stats: PyTree, tx: optax.GradientTransformation) -> "TrainState":
        return cls(
            step=jnp.zeros((), jnp.int32),
            params=params,
            batch_stats=batch_stats,
            opt_state=tx.init(params),
            tx=tx,
        )

    def apply_gradients(self, grads: PyTree, batch_stats: PyTree) -> "TrainState":
        updates, opt_state = self.tx.update(grads, self.opt_state, self.params)
        return self.replace(
            step=self.step + 1,
            params=optax.apply_updates(self.params, updates),
            batch_stats=batch_stats,
            opt_state=opt_state,
        )


def make_optimizer(lr: float, config) -> optax.GradientTransformation:
    """Adam whose learning rate is a value in the optimizer state, not a constant of the compiled
    step: runs that differ only in their learning rate share one persistent-cache entry."""
    return optax.inject_hyperparams(optax.adam, static_args=("b1", "b2"))(
        learning_rate=lr, b1=config.optim.b1, b2=config.optim.b2)


def with_learning_rate(opt_state: PyTree, lr: float) -> PyTree:
    """`opt_state` (from `make_optimizer`) with its learning rate set to `lr`: a resumed run uses
    the learning rate it is given, not the one stored in its checkpoint."""
    hyper = dict(opt_state.hyperparams)
    hyper["learning_rate"] = jnp.asarray(lr, jnp.asarray(hyper["learning_rate"]).dtype)
    return opt_state._replace(hyperparams=hyper)


def _frames_first(batch: dict) -> tuple[jax.Array, jax.Array]:
    """(B,H,W,3) target and (B,R,H,W,3) references -> (R+1, B, H, W, 3), target first."""
    tgt, refs = batch["tgt_img"], batch["ref_imgs"]
    return jnp.concatenate([tgt[None], jnp.moveaxis(refs, 1, 0)], axis=0), tgt


def depth_pose_forward(depth_net: DepthNet, pose_net: PoseNet, params: PyTree, batch_stats: PyTree,
                       batch: dict, train: bool):
    """Runs both networks on a training sample.

    The depth net sees all R+1 frames in one call and the pose net all 2R ordered pairs
    (target->ref_i, then ref_i->target) in one call, so each network is traced once.
    Returns (tgt_depth, ref_depths, poses, poses_inv, tgt_features, new_batch_stats).
    """
    frames, tgt = _frames_first(batch)
    n_frames, b, h, w, _ = frames.shape
    r = n_frames - 1
    x = normalize_image(frames.reshape(n_frames * b, h, w, 3))
    mutable = ["batch_stats"] if train else False
    out = depth_net.apply({"params": params["depth"], "batch_stats": batch_stats["depth"]}, x,
                          train=train, return_features=True, mutable=mutable)
    (depth, feats), depth_updates = out if train else (out, {"batch_stats": batch_stats["depth"]})
    depth = depth.reshape(n_frames, b, h, w, 1)
    refs = frames[1:]
    tgt_rep = jnp.broadcast_to(tgt[None], refs.shape)
    first = normalize_image(jnp.concatenate([tgt_rep, refs], 0).reshape(2 * r * b, h, w, 3))
    second = normalize_image(jnp.concatenate([refs, tgt_rep], 0).reshape(2 * r * b, h, w, 3))
    out = pose_net.apply({"params": params["pose"], "batch_stats": batch_stats["pose"]}, first, second,
                         train=train, mutable=mutable)
    pose, pose_updates = out if train else (out, {"batch_stats": batch_stats["pose"]})
    pose = pose.reshape(2, r, b, 6)
    new_stats = {"depth": depth_updates["batch_stats"], "pose": pose_updates["batch_stats"]}
    tgt_feats = [f[:b] for f in feats]
    return (depth[0], [depth[i + 1] for i in range(r)], [pose[0, i] for i in range(r)],
            [pose[1, i] for i in range(r)], tgt_feats, new_stats)


def make_depth_step(depth_net: DepthNet, pose_net: PoseNet, weights: losses.LossWeights,
                    teacher: SegNet | None = None) -> Callable:
    """Stage 1 (teacher=None) or stage 2 (with the frozen teacher) train step.

    step(state, batch, rng, teacher_vars) -> (state, metrics); `teacher_vars` is ignored
    (pass None) in stage 1.
    """

    def step(state: TrainState, batch: dict, rng: jax.Array, teacher_vars: PyTree):
        teacher_feats = None
        if teacher is not None:
            teacher_feats = teacher.apply(teacher_vars, normalize_image(batch["tgt_img"]), train=False,
                                          method=SegNet.encode)
            teacher_feats = jax.lax.stop_gradient(teacher_feats)

        def loss_fn(params):
            tgt_depth, ref_depths, poses, poses_inv, feats, new_stats = depth_pose_forward(
                depth_net, pose_net, params, state.batch_stats, batch, train=True)
            loss, aux = losses.total_loss(
                batch["tgt_img"], [batch["ref_imgs"][:, i] for i in range(batch["ref_imgs"].shape[1])],
                tgt_depth, ref_depths, poses, poses_inv, batch["K"],
                pseudo_depth=batch.get("pseudo_depth"),
                feats=feats if teacher is not None else None,
                teacher_feats=teacher_feats, weights=weights, rng=rng)
            return loss, (aux, new_stats)

        (loss, (aux, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), **aux}
        return state.apply_gradients(grads, new_stats), metrics

    return step


def make_photo_eval(depth_net: DepthNet, pose_net: PoseNet, weights: losses.LossWeights) -> Callable:
    """Validation without GT depth (SC-Depth's photometric validation): both networks in eval mode
    on an unaugmented sample; returns (L_view of the batch, target depth).

    fn(params, batch_stats, batch) with the `TrainState` trees and a training batch (no pseudo
    depth needed).
    """

    def fn(params: PyTree, batch_stats: PyTree, batch: dict):
        tgt_depth, ref_depths, poses, poses_inv, _, _ = depth_pose_forward(
            depth_net, pose_net, params, batch_stats, batch, train=False)
        photo, _, _ = losses.photo_and_geometry_loss(
            batch["tgt_img"], [batch["ref_imgs"][:, i] for i in range(batch["ref_imgs"].shape[1])],
            tgt_depth, ref_depths, poses, poses_inv, batch["K"], **weights.photometric_options())
        return photo, tgt_depth

    return fn


def segmentation_loss(logits: jax.Array, labels: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean cross-entropy over labelled pixels and pixel accuracy; IGNORE_LABEL is skipped."""
    valid = labels != IGNORE_LABEL
    safe = jnp.where(valid, labels, 0)
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, safe)
    n = jnp.maximum(valid.sum(), 1)
    loss = jnp.where(valid, ce, 0.0).sum() / n
    acc = jnp.where(valid, jnp.argmax(logits, -1) == safe, False).sum() / n
    return loss, acc


def make_teacher_step(seg_net: SegNet) -> Callable:
    """Semantic-teacher pretraining step on segmentation labels; the state's trees hold the
    SegNet's variables under "seg"."""

    def step(state: TrainState, batch: dict, rng: jax.Array, teacher_vars: PyTree):
        del rng, teacher_vars

        def loss_fn(params):
            logits, updates = seg_net.apply({"params": params["seg"], "batch_stats": state.batch_stats["seg"]},
                                            normalize_image(batch["tgt_img"]), train=True,
                                            mutable=["batch_stats"])
            loss, acc = segmentation_loss(logits, batch["label"])
            return loss, (acc, {"seg": updates["batch_stats"]})

        (loss, (acc, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "pixel_acc": acc}
        return state.apply_gradients(grads, new_stats), metrics

    return step
