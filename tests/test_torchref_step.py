"""The PyTorch stage-2 step (tests/reference/step.py, what `tools/bench.py torch` times) computes
borejax's step: from the same weights and batch, the same loss terms, gradients, BatchNorm
statistics and Adam update, compared in float64 (see `both_steps`). On the smoke config's
networks (mpvit_micro DepthNet and teacher): MPViT-tiny's layers, fewer and narrower, so less to
compile; the published architecture's parity is tests/test_torchref_nets.py's and the model tests'."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import traverse_util

from borejax import convert, losses, steps, train
from borejax.configs import smoke
from borejax.models import DepthNet, PoseNet, SegNet, encoder_config, init_variables
from tests.reference import nets as torch_nets
from tests.marks import slow
from tests.reference import step as torch_step

CFG = smoke.get_config()
H, W, B, R = CFG.data.height, CFG.data.width, CFG.batch_size, 2
LR = 1e-4
# The module fixture (the float64 step's compile) is most of the module's time: the slow tier
# (`-m "not slow"` leaves it out; tests/test_torchref_losses.py and _nets.py stay).
pytestmark = slow()


def _flat(tree) -> dict:
    return {"/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(tree).items()}


def _randomise_bn(*nets, seed=5):
    """Non-trivial running statistics, so that the update of the statistics is checked too."""
    g = torch.Generator().manual_seed(seed)
    for net in nets:
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=g))
                m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=g))


def _to_borejax(state_dict: dict, model: str) -> dict:
    # Copies: .numpy() shares the tensor's memory, which the optimizer then updates in place.
    return convert.from_torch({k: v.detach().numpy().copy() for k, v in state_dict.items()}, model,
                              encoder=CFG.model.encoder, dtype=np.float64)


def _torch_encoder(name: str) -> torch_nets.EncoderConfig:
    return torch_nets.EncoderConfig(**dataclasses.asdict(encoder_config(name)))


def _vanishing_floor(grads: dict) -> dict:
    """Per network, the gradient size below which a leaf is zero but for rounding: 1e-9 of the
    network's largest gradient (in float64 they are ~1e-17 of it, the smallest real ones 1e-5).
    Such leaves are biases whose only effect is a per-channel constant ahead of a training-mode
    BatchNorm (directly or through a 1x1 conv), which removes it."""
    return {net: 1e-9 * max(np.max(np.abs(w)) for k, w in grads.items() if k.startswith(net + "/"))
            for net in ("depth", "pose")}


def _grads_to_borejax(net: torch.nn.Module, model: str) -> dict:
    """The gradients of `net`'s parameters, laid out as borejax params (buffers fill the rest)."""
    sd = net.state_dict(keep_vars=True)
    values = {k: (v.grad if v.grad is not None else torch.zeros_like(v)) if isinstance(v, torch.nn.Parameter) else v
              for k, v in sd.items()}
    return _to_borejax(values, model)["params"]


def _float64(tree):
    return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), tree)


@pytest.fixture(scope="module")
def both_steps():
    """One step of each from the same weights and batch, both in float64.

    In float32 the PoseNet leaves are not comparable across frameworks or CPUs: at this size its
    gradient jumps with rounding-level changes of the input (a ReLU or max-pool decision flips
    somewhere in the 8x(4x6) and 8x(2x3) maps of layer3/layer4 and the head), so a 1e-6 relative
    change of the target image alone moves `layer3_1/conv2/kernel`'s gradient by 9% within
    borejax, in float32 and float64 alike, while dL/dpose moves by 1e-6. Two correct float32 steps
    (PyTorch and XLA, or XLA on an AVX2 and an AVX-512 host) then differ there by percents
    (issue 33). In float64 rounding is too small to flip those decisions: the two steps agree to
    ~5e-8 (the float32 constants both keep, e.g. GELU's sqrt(1/2)), which is what the tolerances
    below check with margin. The fast CPU kernels (shifted sums, the written-out VJPs) run the
    same code in float64."""
    step, data = torch_step.build(H, W, B, refs=R, seed=0, lr=LR, encoder=_torch_encoder(CFG.model.encoder),
                                  teacher_encoder=_torch_encoder(CFG.model.teacher_encoder))
    _randomise_bn(step.depth_net, step.pose_net, step.teacher)
    dv = _to_borejax(step.depth_net.state_dict(), "depthnet")
    pv = _to_borejax(step.pose_net.state_dict(), "posenet")
    tv = _to_borejax(step.teacher.state_dict(), CFG.model.teacher_encoder)
    for net in (step.depth_net, step.pose_net, step.teacher):
        net.double()
    data = {k: v.double() for k, v in data.items()}

    teacher = SegNet(num_classes=CFG.model.num_classes, encoder=CFG.model.teacher_encoder)
    teacher_vars = init_variables(teacher, 1, jax.ShapeDtypeStruct((1, H, W, 3), jnp.float32), train=False)
    teacher_vars = _float64({"params": {**teacher_vars["params"], "encoder": tv["params"]},
                             "batch_stats": {**teacher_vars["batch_stats"], "encoder": tv["batch_stats"]}})
    params = {"depth": dv["params"], "pose": pv["params"]}  # float64 already (_to_borejax)
    stats = {"depth": dv["batch_stats"], "pose": pv["batch_stats"]}
    batch = {
        "tgt_img": data["tgt_img"].permute(0, 2, 3, 1).numpy(),
        "ref_imgs": data["ref_imgs"].permute(0, 1, 3, 4, 2).numpy(),
        "K": data["K"].numpy(),
        "pseudo_depth": data["pseudo_depth"].permute(0, 2, 3, 1).numpy(),
    }
    with jax.enable_x64(True):  # scoped: this module's arrays only, not the worker's other tests
        state = steps.TrainState.create(params, stats, train.make_optimizer(LR, CFG))
        jax_step = jax.jit(steps.make_depth_step(DepthNet(encoder=CFG.model.encoder), PoseNet(), losses.LossWeights(),
                                                 teacher))
        new_state, jax_metrics = jax_step(state, batch, jax.random.PRNGKey(0), teacher_vars)
        assert new_state.params["pose"]["decoder"]["convs_pose_2"]["kernel"].dtype == jnp.float64
        # optax's first Adam moment after one step is (1 - b1)·g: borejax's gradient.
        jax_grads = _float64(jax.tree_util.tree_map(lambda m: m / (1 - CFG.optim.b1),
                                                    new_state.opt_state.inner_state[0].mu))
        jax_metrics = {k: float(v) for k, v in jax_metrics.items()}
        jax_after = {"params": _float64(new_state.params), "batch_stats": _float64(new_state.batch_stats)}

    torch_metrics = step(data)
    torch_grads = {"depth": _grads_to_borejax(step.depth_net, "depthnet"),
                   "pose": _grads_to_borejax(step.pose_net, "posenet")}
    after = {"depth": _to_borejax(step.depth_net.state_dict(), "depthnet"),
             "pose": _to_borejax(step.pose_net.state_dict(), "posenet")}
    torch_after = {kind: {net: v[kind] for net, v in after.items()} for kind in ("params", "batch_stats")}
    return {"jax": jax_metrics, "torch": torch_metrics, "params0": params, "stats0": stats, "jax_after": jax_after,
            "jax_grads": jax_grads, "torch_grads": torch_grads, "torch_after": torch_after}


def test_same_loss_terms_and_gradient_norm(both_steps):
    j, t = both_steps["jax"], both_steps["torch"]
    for key in ("loss", "photo", "geometry", "boundary", "semantic"):
        assert t[key] > 0, key
        np.testing.assert_allclose(t[key], j[key], rtol=1e-9, err_msg=key)  # ~1e-11 measured
    np.testing.assert_allclose(t["grad_norm"], j["grad_norm"], rtol=1e-9)


def test_same_gradients_leaf_by_leaf(both_steps):
    want, got = _flat(both_steps["jax_grads"]), _flat(both_steps["torch_grads"])
    assert want.keys() == got.keys()
    floors = _vanishing_floor(want)
    worst, vanishing = {}, []
    for k, w in want.items():
        scale = np.max(np.abs(w))
        if k.startswith("depth/decoder/globalattentions_4"):  # built, never used: no gradient in either
            assert scale == 0 and np.max(np.abs(got[k])) == 0, k
            continue
        assert scale > 0, k
        floor = floors[k.split("/")[0]]
        if scale < floor:  # zero in both but for rounding: not compared
            assert np.max(np.abs(got[k])) < floor, k
            vanishing.append(k)
            continue
        worst[k] = np.max(np.abs(got[k] - w)) / scale
    assert len(vanishing) < 0.05 * len(want), vanishing
    bad = {k: v for k, v in worst.items() if v > 1e-6}  # ~2e-8 measured: float32 constants
    assert not bad, sorted(bad.items(), key=lambda kv: -kv[1])[:10]


def test_same_adam_update_and_batch_statistics(both_steps):
    before = _flat(both_steps["params0"])
    j_after = _flat(both_steps["jax_after"]["params"])
    g = _flat(both_steps["jax_grads"])
    t_after = _flat(both_steps["torch_after"]["params"])
    checked = 0
    for k, w in before.items():
        # Where the gradient is clearly non-zero and well above Adam's eps (1e-8), the first step
        # moves a weight by lr·g/(|g| + eps) ≈ lr·sign(g) in both; nearer eps the step magnifies
        # rounding in g, and near-zero gradients may round to either sign: those are left out.
        clear = np.abs(g[k]) > max(1e-3 * np.max(np.abs(g[k])), 1e-6)
        dj, dt = (j_after[k] - w)[clear], (t_after[k] - w)[clear]
        # A relative error e of g moves lr·g/(|g| + eps) by at most lr·e·eps/|g|: with e up to ~7e-5
        # at 1e-3 of a leaf's largest entry and |g| >= 1e-6 that is under lr·1e-6.
        tol = LR * 1e-5
        assert np.all(np.abs(dt - dj) <= tol), (k, np.max(np.abs(dt - dj) - tol))
        checked += clear.sum()
    assert checked > 0.5 * sum(v.size for v in before.values())
    j_stats = _flat(both_steps["jax_after"]["batch_stats"])
    t_stats = _flat(both_steps["torch_after"]["batch_stats"])
    old = _flat(both_steps["stats0"])
    assert j_stats.keys() == t_stats.keys() == old.keys()
    for k in j_stats:
        # Running variances too: both fold in the unbiased batch variance (layers.BatchNormTrain).
        # Measured against each leaf's largest entry, as the gradients: near-zero means carry the
        # float32 constants' ~1e-8 at the scale of the whole leaf.
        scale = np.max(np.abs(t_stats[k]))
        assert np.max(np.abs(t_stats[k] - j_stats[k])) <= 1e-6 * scale, (k, np.max(np.abs(t_stats[k] - j_stats[k])) / scale)
        assert not np.allclose(j_stats[k], old[k], rtol=1e-4, atol=1e-6), k  # the step moved it
