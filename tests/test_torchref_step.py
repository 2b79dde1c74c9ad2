"""The PyTorch stage-2 step (borejax/torchref/step.py, what `tools/bench.py torch` times) computes
borejax's step: from the same weights and batch, the same loss terms, gradients, BatchNorm
statistics and Adam update."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import traverse_util

from borejax import convert, losses, steps, train
from borejax.models import DepthNet, PoseNet, SegNet, init_variables
from borejax.torchref import step as torch_step

H, W, B, R = 64, 96, 2, 2
LR = 1e-4
# One worker builds the module fixture (a 2-minute compile of the jitted step) for all three tests.
pytestmark = pytest.mark.xdist_group("torchref_step")


class _Cfg:  # the fields train.make_optimizer reads
    class optim:
        b1, b2 = 0.9, 0.999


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
    return convert.from_torch({k: v.detach().numpy().copy() for k, v in state_dict.items()}, model)


def _vanishing_floor(grads: dict) -> dict:
    """Per network, the gradient size below which a leaf is zero but for rounding: 1e-6 of the
    network's largest gradient. Such leaves are the biases added right before a training-mode
    BatchNorm, which removes any per-channel constant."""
    return {net: 1e-6 * max(np.max(np.abs(w)) for k, w in grads.items() if k.startswith(net + "/"))
            for net in ("depth", "pose")}


def _grads_to_borejax(net: torch.nn.Module, model: str) -> dict:
    """The gradients of `net`'s parameters, laid out as borejax params (buffers fill the rest)."""
    sd = net.state_dict(keep_vars=True)
    values = {k: (v.grad if v.grad is not None else torch.zeros_like(v)) if isinstance(v, torch.nn.Parameter) else v
              for k, v in sd.items()}
    return _to_borejax(values, model)["params"]


@pytest.fixture(scope="module")
def both_steps():
    step, data = torch_step.build(H, W, B, refs=R, seed=0, lr=LR)
    _randomise_bn(step.depth_net, step.pose_net, step.teacher)
    dv = _to_borejax(step.depth_net.state_dict(), "depthnet")
    pv = _to_borejax(step.pose_net.state_dict(), "posenet")
    tv = _to_borejax(step.teacher.state_dict(), "segnet_encoder")

    teacher = SegNet(num_classes=7)
    teacher_vars = init_variables(teacher, 1, jax.ShapeDtypeStruct((1, H, W, 3), jnp.float32), train=False)
    teacher_vars = {"params": {**teacher_vars["params"], "encoder": tv["params"]},
                    "batch_stats": {**teacher_vars["batch_stats"], "encoder": tv["batch_stats"]}}
    params = {"depth": dv["params"], "pose": pv["params"]}
    stats = {"depth": dv["batch_stats"], "pose": pv["batch_stats"]}
    state = steps.TrainState.create(params, stats, train.make_optimizer(LR, _Cfg))
    batch = {
        "tgt_img": data["tgt_img"].permute(0, 2, 3, 1).numpy(),
        "ref_imgs": data["ref_imgs"].permute(0, 1, 3, 4, 2).numpy(),
        "K": data["K"].numpy(),
        "pseudo_depth": data["pseudo_depth"].permute(0, 2, 3, 1).numpy(),
    }
    jax_step = jax.jit(steps.make_depth_step(DepthNet(), PoseNet(), losses.LossWeights(), teacher))
    new_state, jax_metrics = jax_step(state, batch, jax.random.PRNGKey(0), teacher_vars)

    torch_metrics = step(data)
    torch_grads = {"depth": _grads_to_borejax(step.depth_net, "depthnet"),
                   "pose": _grads_to_borejax(step.pose_net, "posenet")}
    after = {"depth": _to_borejax(step.depth_net.state_dict(), "depthnet"),
             "pose": _to_borejax(step.pose_net.state_dict(), "posenet")}
    torch_after = {kind: {net: v[kind] for net, v in after.items()} for kind in ("params", "batch_stats")}
    # optax's first Adam moment after one step is (1 - b1)·g: borejax's gradient.
    jax_grads = jax.tree_util.tree_map(lambda m: m / (1 - _Cfg.optim.b1), new_state.opt_state.inner_state[0].mu)
    return {"jax": jax_metrics, "torch": torch_metrics, "params0": params, "stats0": stats, "jax_state": new_state,
            "jax_grads": jax_grads, "torch_grads": torch_grads, "torch_after": torch_after}


def test_same_loss_terms_and_gradient_norm(both_steps):
    j, t = both_steps["jax"], both_steps["torch"]
    for key in ("loss", "photo", "geometry", "boundary", "semantic"):
        assert t[key] > 0, key
        np.testing.assert_allclose(t[key], float(j[key]), rtol=2e-5, err_msg=key)
    np.testing.assert_allclose(t["grad_norm"], float(j["grad_norm"]), rtol=1e-3)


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
    bad = {k: v for k, v in worst.items() if v > 2e-3}
    assert not bad, sorted(bad.items(), key=lambda kv: -kv[1])[:10]


def test_same_adam_update_and_batch_statistics(both_steps):
    before = _flat(both_steps["params0"])
    j_after = _flat(both_steps["jax_state"].params)
    g = _flat(both_steps["jax_grads"])
    t_after = _flat(both_steps["torch_after"]["params"])
    checked = 0
    for k, w in before.items():
        # Where the gradient is clearly non-zero and well above Adam's eps (1e-8), the first step
        # moves a weight by lr·g/(|g| + eps) ≈ lr·sign(g) in both; nearer eps the step magnifies
        # rounding in g, and near-zero gradients may round to either sign: those are left out.
        clear = np.abs(g[k]) > max(1e-3 * np.max(np.abs(g[k])), 1e-6)
        dj, dt = (j_after[k] - w)[clear], (t_after[k] - w)[clear]
        # Each new weight is rounded to float32 at the weight's own scale: two ulps of it on top.
        tol = LR * 1e-3 + 2 * np.spacing(np.abs(w[clear]))
        assert np.all(np.abs(dt - dj) <= tol), (k, np.max(np.abs(dt - dj) - tol))
        checked += clear.sum()
    assert checked > 0.5 * sum(v.size for v in before.values())
    j_stats = _flat(both_steps["jax_state"].batch_stats)
    t_stats = _flat(both_steps["torch_after"]["batch_stats"])
    old = _flat(both_steps["stats0"])
    assert j_stats.keys() == t_stats.keys() == old.keys()
    for k in j_stats:
        # Running variances too: both fold in the unbiased batch variance (layers.BatchNormTrain).
        np.testing.assert_allclose(t_stats[k], j_stats[k], rtol=1e-4, atol=1e-6, err_msg=k)
        assert not np.allclose(j_stats[k], old[k], rtol=1e-4, atol=1e-6), k  # the step moved it
