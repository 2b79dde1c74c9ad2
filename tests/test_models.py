"""borejax.models: parity with the official PyTorch nets (golden fixtures), shapes, modes, errors."""

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from borejax import convert
from borejax.models import (
    ENCODER_CONFIGS,
    DepthNet,
    PoseNet,
    SegNet,
    depth_from_logits,
    encoder_config,
    init_variables,
    normalize_image,
)
from borejax.models import layers
from borejax.models.posenet import PoseDecoder, ResnetEncoder

# A module fixture is built once per xdist worker: the tests sharing a compiled run stay on one
# worker (pyproject's --dist loadgroup), else a second worker compiles it again.
GOLDEN_RUN_GROUP = pytest.mark.xdist_group("models_golden_depthnet")
SMALL_RUN_GROUP = pytest.mark.xdist_group("models_small_depthnet")
UNUSED_DECODER_PARAMS = 284_904  # decoder.globalattentions.4: built by the official code, never used


def nhwc(a):
    return np.transpose(a, (0, 2, 3, 1))


def rel_err(actual, ref):
    ref = np.asarray(ref)
    return float(np.max(np.abs(np.asarray(actual) - ref)) / np.max(np.abs(ref)))


def n_params(variables):
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"]))


def state_dict_of(data):
    return {k[len("state_dict/"):]: v for k, v in data.items() if k.startswith("state_dict/")}


# --- DepthNet parity ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def depth_golden(golden):
    return golden("depthnet_tiny_256x320.npz")


@pytest.fixture(scope="module")
def depth_vars(depth_golden):
    return convert.from_torch(state_dict_of(depth_golden), "depthnet")


@pytest.fixture(scope="module")
def depth_run(depth_golden, depth_vars):
    """Features and logits of one jitted encode → decode pass (the only 256x320 compile of DepthNet)."""

    def run(module, x):
        features = module.encode(x)
        return features, module.decode(features)

    x = jnp.asarray(nhwc(depth_golden["input"]))
    features, logits = jax.jit(lambda v, x: DepthNet().apply(v, x, method=run))(depth_vars, x)
    return [np.asarray(f) for f in features], np.asarray(logits)


@GOLDEN_RUN_GROUP
@pytest.mark.parametrize("i", range(5))
def test_encoder_feature_parity(depth_golden, depth_run, i):
    features, _ = depth_run
    ref = nhwc(depth_golden[f"enc_feat_{i}"])
    assert features[i].shape == ref.shape
    assert rel_err(features[i], ref) <= 1e-4


@GOLDEN_RUN_GROUP
def test_depthnet_logits_and_depth_parity(depth_golden, depth_run):
    _, logits = depth_run
    assert rel_err(logits, nhwc(depth_golden["disp_logits"])) <= 1e-3
    assert rel_err(depth_from_logits(logits), nhwc(depth_golden["depth"])) <= 1e-4


def test_decoder_alone_from_stored_features(depth_golden, depth_vars):
    features = [jnp.asarray(nhwc(depth_golden[f"enc_feat_{i}"])) for i in range(5)]
    logits = jax.jit(lambda v, f: DepthNet().apply(v, f, method=DepthNet.decode))(depth_vars, features)
    assert rel_err(logits, nhwc(depth_golden["disp_logits"])) <= 1e-3


def test_depthnet_parameter_count(depth_golden, depth_vars):
    assert n_params(depth_vars) == 8_380_041
    assert int(depth_golden["n_params_depthnet"]) - UNUSED_DECODER_PARAMS == 8_380_041
    fresh = jax.eval_shape(lambda: DepthNet().init(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3))))
    assert n_params(fresh) == 8_380_041


# --- PoseNet parity ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pose_golden(golden):
    return golden("posenet_r18_256x320.npz")


@pytest.fixture(scope="module")
def pose_vars(pose_golden):
    return convert.from_torch(state_dict_of(pose_golden), "posenet")


def test_posenet_parity(pose_golden, pose_vars):
    tgt = jnp.asarray(nhwc(pose_golden["input_img1"]))
    ref = jnp.asarray(nhwc(pose_golden["input_img2"]))

    def run(v, tgt, ref):
        pose = PoseNet().apply(v, tgt, ref)
        sub = {c: v[c]["encoder"] for c in v}
        feature = ResnetEncoder().apply(sub, jnp.concatenate([tgt, ref], -1))[-1]
        pose_map = PoseDecoder().apply({"params": v["params"]["decoder"]}, feature)
        return pose, feature, pose_map

    pose, feature, pose_map = jax.jit(run)(pose_vars, tgt, ref)
    assert pose.shape == (1, 6)
    assert rel_err(pose, pose_golden["pose"]) <= 1e-4
    assert rel_err(feature, nhwc(pose_golden["enc_feat_4"])) <= 1e-4
    assert rel_err(pose_map, nhwc(pose_golden["pose_conv_out"])) <= 1e-4


def test_posenet_parameter_count(pose_golden, pose_vars):
    assert n_params(pose_vars) == int(pose_golden["n_params_posenet"]) - int(pose_golden["n_params_unused_fc"])


# --- shapes, modes and errors (no 256x320 compiles) ---------------------------------------------


@pytest.mark.parametrize("name", ["mpvit_tiny", "mpvit_xsmall", "mpvit_small", "mpvit_base"])
def test_depthnet_shapes_every_size(name):
    model = DepthNet(encoder=name)
    variables = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3))))
    channels = encoder_config(name).feature_channels
    for h, w in [(256, 320), (256, 832)]:
        x = jax.ShapeDtypeStruct((2, h, w, 3), jnp.float32)
        depth, features = jax.eval_shape(lambda v, x: model.apply(v, x, return_features=True), variables, x)
        assert depth.shape == (2, h, w, 1)
        strides = (2, 4, 8, 16, 32)
        assert [f.shape for f in features] == [(2, h // s, w // s, c) for s, c in zip(strides, channels)]


def test_encoder_configs():
    assert set(ENCODER_CONFIGS) >= {"mpvit_tiny", "mpvit_xsmall", "mpvit_small", "mpvit_base", "mpvit_tiny_mlp4"}
    tiny, teacher = encoder_config("mpvit_tiny"), encoder_config("mpvit_tiny_mlp4")
    assert tiny.feature_channels == (64, 96, 176, 216, 216)
    assert teacher.feature_channels == tiny.feature_channels and teacher.mlp_ratio == 4
    with pytest.raises(ValueError, match="mpvit_huge"):
        encoder_config("mpvit_huge")


@pytest.fixture(scope="module")
def small_depthnet():
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 64, 64, 3))
    return x, init_variables(DepthNet(), 0, x)


@pytest.fixture(scope="module")
def small_depthnet_run(small_depthnet):
    """One compile at 64x64: eval-mode call, features, decode, and a train-mode call."""
    x, variables = small_depthnet
    model = DepthNet()

    def run(v, x):
        depth, features = model.apply(v, x, return_features=True)
        logits = model.apply(v, features, method=DepthNet.decode)
        depth_train, updates = model.apply(v, x, train=True, mutable=["batch_stats"])
        return depth, features, logits, depth_train, updates

    return jax.jit(run)(variables, x)


@SMALL_RUN_GROUP
def test_depthnet_call_matches_encode_decode(small_depthnet_run):
    depth, features, logits, _, _ = small_depthnet_run
    np.testing.assert_allclose(depth, depth_from_logits(logits), rtol=1e-6)
    assert depth.shape == (2, 64, 64, 1) and len(features) == 5
    assert float(depth.min()) > 1 / 10.01 and float(depth.max()) < 100


@SMALL_RUN_GROUP
def test_batchnorm_train_mode_updates_batch_stats(small_depthnet, small_depthnet_run):
    x, variables = small_depthnet
    depth_eval, _, _, depth_train, updates = small_depthnet_run
    old = flax.traverse_util.flatten_dict(variables["batch_stats"])
    new = flax.traverse_util.flatten_dict(updates["batch_stats"])
    assert old.keys() == new.keys()
    assert all(not np.allclose(old[k], new[k]) for k in old)
    # PyTorch momentum 0.1: running = 0.9·running + 0.1·batch statistic (first stem BN, mean)
    kernel = variables["params"]["encoder"]["stem_0"]["conv"]["kernel"]
    stem_conv = jax.lax.conv_general_dilated(x, kernel, (2, 2), ((1, 1), (1, 1)),
                                             dimension_numbers=("NHWC", "HWIO", "NHWC"))
    old_mean = variables["batch_stats"]["encoder"]["stem_0"]["bn"]["mean"]
    new_mean = updates["batch_stats"]["encoder"]["stem_0"]["bn"]["mean"]
    np.testing.assert_allclose(new_mean, 0.9 * old_mean + 0.1 * stem_conv.mean((0, 1, 2)), rtol=1e-4, atol=1e-6)
    assert not np.allclose(depth_train, depth_eval)


def test_posenet_and_segnet_train_mode():
    a = jax.random.normal(jax.random.PRNGKey(0), (2, 64, 64, 3))
    b = jax.random.normal(jax.random.PRNGKey(1), (2, 64, 64, 3))
    pose_vars = init_variables(PoseNet(), 0, a, b)
    pose, upd = jax.jit(lambda v, a, b: PoseNet().apply(v, a, b, train=True, mutable=["batch_stats"]))(pose_vars, a, b)
    assert pose.shape == (2, 6)
    assert not np.allclose(upd["batch_stats"]["encoder"]["encoder"]["bn1"]["mean"],
                           pose_vars["batch_stats"]["encoder"]["encoder"]["bn1"]["mean"])

    seg = SegNet(num_classes=7)
    seg_vars = init_variables(seg, 0, a)

    def run(v, a):
        logits, upd = seg.apply(v, a, train=True, mutable=["batch_stats"])
        return logits, upd, seg.apply(v, a, method=SegNet.encode)

    logits, upd, features = jax.jit(run)(seg_vars, a)
    assert logits.shape == (2, 64, 64, 7)
    assert [f.shape[-1] for f in features] == list(encoder_config("mpvit_tiny").feature_channels)
    assert upd["batch_stats"].keys() == seg_vars["batch_stats"].keys()


@pytest.mark.parametrize("shape", [(1, 100, 320, 3), (1, 256, 330, 3), (1, 48, 64, 3)])
def test_non_multiple_of_32_raises(shape):
    x = jax.ShapeDtypeStruct(shape, jnp.float32)
    for init in (lambda: DepthNet().init(jax.random.PRNGKey(0), x),
                 lambda: PoseNet().init(jax.random.PRNGKey(0), x, x),
                 lambda: SegNet(num_classes=3).init(jax.random.PRNGKey(0), x)):
        with pytest.raises(ValueError, match=r"multiples of 32.*" + str(shape[1])):
            jax.eval_shape(init)


def test_init_variables_matches_module_init_structure():
    x = jnp.zeros((1, 64, 64, 3))
    fast = init_variables(PoseNet(), 3, x, x)
    reference = jax.eval_shape(lambda: PoseNet().init(jax.random.PRNGKey(0), x, x))
    assert jax.tree.map(lambda a: a.shape, fast) == jax.tree.map(lambda a: a.shape, reference)
    again = init_variables(PoseNet(), 3, x, x)
    assert jax.tree.all(jax.tree.map(np.array_equal, fast, again))
    kernel = fast["params"]["decoder"]["conv_squeeze"]["kernel"]  # fan_in 512
    assert abs(float(np.std(kernel)) * np.sqrt(512) - 1) < 0.05 and np.abs(kernel).max() <= 2 / np.sqrt(512) / 0.8796
    assert not np.any(fast["params"]["decoder"]["conv_squeeze"]["bias"])
    assert np.all(fast["batch_stats"]["encoder"]["encoder"]["bn1"]["var"] == 1)


# --- layers ------------------------------------------------------------------------------------


def _bilinear_reference(x):
    """numpy F.interpolate(scale_factor=2, mode="bilinear", align_corners=False), NHWC."""

    def axis(x, ax):
        n = x.shape[ax]
        src = np.maximum((np.arange(2 * n) + 0.5) / 2 - 0.5, 0)
        i0 = np.floor(src).astype(int)
        i1 = np.minimum(i0 + 1, n - 1)
        lam = (src - i0).reshape([-1 if a == ax else 1 for a in range(x.ndim)])
        return np.take(x, i0, axis=ax) * (1 - lam) + np.take(x, i1, axis=ax) * lam

    return axis(axis(x, 1), 2)


def test_upsample2x_bilinear_matches_pytorch_semantics():
    x = np.random.default_rng(0).normal(size=(2, 5, 7, 3)).astype(np.float32)
    np.testing.assert_allclose(layers.upsample2x_bilinear(jnp.asarray(x)), _bilinear_reference(x), atol=1e-6)
    torch = pytest.importorskip("torch")
    ref = torch.nn.functional.interpolate(torch.from_numpy(nhwc_to_nchw(x)), scale_factor=2, mode="bilinear",
                                          align_corners=False).numpy()
    np.testing.assert_allclose(layers.upsample2x_bilinear(jnp.asarray(x)), nhwc(ref), atol=1e-6)


def nhwc_to_nchw(a):
    return np.ascontiguousarray(np.transpose(a, (0, 3, 1, 2)))


def _assert_impls_agree(layer, x, param_atol):
    """Outputs and gradients of `layer` (non-zero parameters) traced the CPU way ("shifted":
    written-out VJPs) and as single XLA conv / dot ops with autodiff ("conv")."""
    variables = jax.tree.map(lambda a: a + 0.1, layer.init(jax.random.PRNGKey(1), x))  # non-zero bias
    ct = jax.random.normal(jax.random.PRNGKey(2), layer.apply(variables, x).shape)

    def loss(v, x):
        return jnp.sum(jnp.sin(layer.apply(v, x)) * ct)

    out = {}
    for impl in ("shifted", "conv"):
        with layers.depthwise_impl(impl):
            out[impl] = jax.jit(layer.apply)(variables, x), jax.jit(jax.grad(loss, (0, 1)))(variables, x)
    (y_s, (gv_s, gx_s)), (y_c, (gv_c, gx_c)) = out["shifted"], out["conv"]
    np.testing.assert_allclose(y_s, y_c, atol=1e-5)
    np.testing.assert_allclose(gx_s, gx_c, atol=1e-5)
    assert jax.tree.structure(gv_s) == jax.tree.structure(gv_c)
    for a, b in zip(jax.tree.leaves(gv_s), jax.tree.leaves(gv_c)):
        np.testing.assert_allclose(a, b, atol=param_atol, rtol=1e-5)


@pytest.mark.parametrize("make", [lambda: layers.PointwiseConv(6, 1), lambda: layers.PointwiseConv(6, 2),
                                  lambda: layers.PointwiseConv(6, 1, use_bias=False), lambda: layers.Dense(6)],
                         ids=["pointwise", "pointwise-stride2", "pointwise-no-bias", "dense"])
def test_dense_vjp_matches_autodiff(make):
    """1x1 convs and Dense layers: `layers.dense`'s VJP against XLA's conv / dot."""
    _assert_impls_agree(make(), jax.random.normal(jax.random.PRNGKey(0), (2, 7, 5, 4)), 1e-5)


@pytest.mark.parametrize("shape", [(3, 6, 10, 5), (2, 4, 7, 3), (16, 8)], ids=["groups-5", "groups-7", "2d"])
def test_batch_norm_train_matches_flax(shape):
    """`BatchNormTrain` (what training uses) against nn.BatchNorm: same variables, output,
    running mean and gradients of params and input, and PyTorch's running variance (the unbiased
    batch variance); the same on the plain-sum path off the CPU's; and the VJP of the returned
    statistics against autodiff of the same formulas."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=shape).astype(np.float32) * 2 + 1)
    w = jnp.asarray(rng.normal(size=shape).astype(np.float32))
    ref = nn.BatchNorm(use_running_average=False, momentum=layers.BN_MOMENTUM, epsilon=layers.BN_EPS)
    new = layers.BatchNormTrain()
    v = ref.init(jax.random.PRNGKey(0), x)
    assert jax.tree.structure(v) == jax.tree.structure(new.init(jax.random.PRNGKey(0), x))
    v = jax.tree.map(lambda a: a + jnp.asarray(rng.normal(size=a.shape).astype(np.float32)) * 0.3, v)

    def run(mod):
        def loss(p, x):
            y, upd = mod.apply({"params": p, "batch_stats": v["batch_stats"]}, x, mutable=["batch_stats"])
            return jnp.sum(y * w) + 0.01 * jnp.sum(y ** 3), (y, upd)
        return jax.grad(loss, (0, 1), has_aux=True)(v["params"], x)

    (gp_r, gx_r), (y_r, u_r) = run(ref)
    n = x.size // shape[-1]
    m, old = layers.BN_MOMENTUM, v["batch_stats"]["var"]
    # flax's new term is (1 - m)·σ²; PyTorch's (1 - m)·σ²·n/(n - 1).
    torch_var = m * old + (u_r["batch_stats"]["var"] - m * old) * (n / (n - 1))
    assert np.min(np.abs(torch_var - u_r["batch_stats"]["var"])) > 1e-3  # the two differ here
    with layers.depthwise_impl("conv"):
        plain = run(new)
    for (gp_n, gx_n), (y_n, u_n) in (run(new), plain):
        np.testing.assert_allclose(y_n, y_r, atol=2e-6)
        np.testing.assert_allclose(u_n["batch_stats"]["mean"], u_r["batch_stats"]["mean"], atol=1e-6)
        np.testing.assert_allclose(u_n["batch_stats"]["var"], torch_var, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(gx_n, gx_r, rtol=1e-5, atol=1e-5)
        for a, b in zip(jax.tree.leaves(gp_n), jax.tree.leaves(gp_r)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)

    def stats_loss(bn):
        def f(x):
            y, m, var = bn(x)
            return jnp.sum(jnp.sin(y)) + 3 * jnp.sum(m ** 2) + jnp.sum(jnp.sqrt(var))
        return f

    def by_formula(x):
        axes = tuple(range(x.ndim - 1))
        m = x.mean(axes)
        var = jnp.maximum(0.0, (x * x).mean(axes) - m * m)
        return (x - m) * jax.lax.rsqrt(var + 1e-5), m, var

    ones, zeros = jnp.ones(shape[-1]), jnp.zeros(shape[-1])
    np.testing.assert_allclose(jax.grad(stats_loss(lambda x: layers.batch_norm_train(x, ones, zeros, 1e-5)))(x),
                               jax.grad(stats_loss(by_formula))(x), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kernel,stride,mult,size", [(3, 1, 1, (12, 10)), (3, 2, 1, (12, 10)), (3, 2, 1, (11, 9)),
                                                     (7, 1, 1, (12, 10)), (5, 2, 1, (9, 12)), (3, 1, 2, (12, 10)),
                                                     (3, 1, 2, (6, 13))])
def test_depthwise_impls_agree(kernel, stride, mult, size):
    """The shifted sum and its hand-written VJP (kernel and bias) against XLA's grouped conv
    and its autodiff. Output widths 10, 5, 6 and 13 cover the gradients' column groups of 5,
    5 (one group), 6 and 1."""
    x = jax.random.normal(jax.random.PRNGKey(0), (2, *size, 4))
    _assert_impls_agree(layers.DepthwiseConv(4 * mult, kernel, stride), x, 1e-4)
    with pytest.raises(ValueError, match="depthwise impl"):
        with layers.depthwise_impl("fft"):
            pass


def test_activations_and_normalize():
    x = jnp.linspace(-5, 5, 101)
    np.testing.assert_allclose(layers.hardswish(x), x * np.clip(x + 3, 0, 6) / 6, atol=1e-6)
    np.testing.assert_allclose(layers.gelu(jnp.asarray([1.0])), [0.8413447], atol=1e-6)  # erf, not tanh
    img = jnp.full((1, 2, 2, 3), 0.5)
    expected = (0.5 - np.array(layers.IMAGENET_MEAN)) / np.array(layers.IMAGENET_STD)
    np.testing.assert_allclose(normalize_image(img)[0, 0, 0], expected, rtol=1e-6)


@pytest.mark.parametrize("size", [(8, 10), (7, 9), (2, 2)])
def test_max_pool_vjp_matches_autodiff(size):
    """`layers.max_pool3x3_s2` and its written-out VJP against nn.max_pool and autodiff, on
    values drawn from 4 levels so that windows hold tied maxima (after ReLU most do), and at
    odd sizes where the last window hangs over the padding."""
    x = jnp.asarray(np.random.default_rng(1).integers(0, 4, (3, *size, 5)).astype(np.float32))
    w = jax.random.normal(jax.random.PRNGKey(2), (3, (size[0] + 1) // 2, (size[1] + 1) // 2, 5))

    def ref(x):
        return nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))

    np.testing.assert_array_equal(layers.max_pool3x3_s2(x), ref(x))
    g_new = jax.grad(lambda x: jnp.sum(layers.max_pool3x3_s2(x) * w))(x)
    g_ref = jax.grad(lambda x: jnp.sum(ref(x) * w))(x)
    # The same inputs receive gradient (ties go to the same element) ...
    np.testing.assert_array_equal(g_new != 0, g_ref != 0)
    # ... and the same sums (an input that is the maximum of several windows adds their
    # cotangents in another order).
    np.testing.assert_allclose(g_new, g_ref, rtol=1e-6, atol=1e-6)
    # Every output's cotangent lands on exactly one input.
    np.testing.assert_allclose(jnp.sum(g_new), jnp.sum(w), rtol=1e-5)


def test_max_pool_vjp_under_jit_after_a_fused_batch_norm():
    """The PoseNet stem (conv, training-mode BN, ReLU, pool) differentiated under jit, where XLA
    fuses BN + ReLU into the pool's forward and its backward separately and the two copies round
    differently: the stem's gradient still equals autodiff through nn.max_pool. (A backward that
    found each window's winner by `tap == forward output` dropped a third of it here.)"""
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 32, 48, 6))
    k = 0.1 * jax.random.normal(jax.random.PRNGKey(1), (7, 7, 6, 16))
    w = jax.random.normal(jax.random.PRNGKey(2), (2, 8, 12, 16))

    def stem(k, pool):
        y = jax.lax.conv_general_dilated(x, k, (2, 2), ((3, 3), (3, 3)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
        y, _, _ = layers.batch_norm_train(y, jnp.ones(16), jnp.zeros(16), 1e-5)
        return jnp.sum(pool(jax.nn.relu(y)) * w)

    def ref(a):
        return nn.max_pool(a, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))

    grad = jax.jit(jax.grad(stem), static_argnums=1)
    g_new, g_ref = grad(k, layers.max_pool3x3_s2), grad(k, ref)
    np.testing.assert_allclose(g_new, g_ref, rtol=1e-4, atol=1e-5 * float(jnp.max(jnp.abs(g_ref))))


def test_materialized_is_exact():
    """The identity matmul that makes XLA store the depthwise cotangent returns it unchanged,
    over a wide range of magnitudes (a matmul that rounded or flushed would differ)."""
    rng = np.random.default_rng(3)
    t = rng.normal(size=(2, 5, 7, 24)) * 10.0 ** rng.integers(-30, 30, size=(2, 5, 7, 24))
    t = jnp.asarray(t.astype(np.float32))
    np.testing.assert_array_equal(jax.jit(layers._materialized)(t), t)


def _conv_inputs(f, *args) -> list:
    """(input H, W) and padding of each convolution in f's forward pass, nested jaxprs included."""
    def walk(jaxpr):
        for e in jaxpr.eqns:
            if e.primitive.name == "conv_general_dilated":
                yield tuple(e.invars[0].aval.shape[1:3]), e.params["padding"]
            for v in e.params.values():
                inner = getattr(v, "jaxpr", v)
                if hasattr(inner, "eqns"):
                    yield from walk(inner)
    return list(walk(jax.make_jaxpr(f)(*args).jaxpr))


@pytest.mark.parametrize("shape, k, stride, pad, widened", [
    ((3, 2, 3, 16), 3, 1, 1, (3, 3)),  # PoseNet layer4 at 64x96: 2x3 -> 3x3
    ((2, 4, 6, 8), 3, 2, 1, (6, 6)),  # stride 2 onto a 2x3 map
    ((2, 4, 6, 8), 1, 2, 0, (6, 6)),  # its 1x1 downsample
    ((2, 1, 4, 8), 3, 1, 1, (3, 4)),  # one row
    ((2, 4, 4, 6), 7, 2, 3, (6, 6)),  # 7x7 onto 2x2
    ((2, 3, 3, 8), 3, 1, 1, None),  # 9 pixels: XLA's conv is fast there
    ((2, 1, 1, 8), 3, 1, 1, None),  # and on one pixel
])
def test_small_map_conv_matches_lax(shape, k, stride, pad, widened):
    """Convs on tiny maps run on a zero-extended map, then crop: XLA's conv values and
    gradients, only where meant, and not on the export path."""
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    # unit-variance outputs, so that sin() below does not amplify rounding
    w = jnp.asarray(rng.normal(size=(k, k, shape[3], 5)) / np.sqrt(k * k * shape[3]), jnp.float32)
    dn = jax.lax.conv_dimension_numbers(shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    padding = ((pad, pad), (pad, pad))

    def ref(x, w):
        return jax.lax.conv_general_dilated(x, w, (stride, stride), padding, dimension_numbers=dn)

    def ours(x, w):
        with layers.depthwise_impl("shifted"):
            return layers.small_map_conv(x, w, (stride, stride), padding, dimension_numbers=dn)

    assert _conv_inputs(ours, x, w) == [(widened or shape[1:3], padding)]
    assert ours(x, w).shape == ref(x, w).shape
    np.testing.assert_allclose(ours(x, w), ref(x, w), rtol=1e-6, atol=1e-6)
    loss = lambda f: lambda x, w: jnp.sum(jnp.sin(f(x, w)))  # noqa: E731
    for g_ours, g_ref in zip(jax.grad(loss(ours), (0, 1))(x, w), jax.grad(loss(ref), (0, 1))(x, w)):
        np.testing.assert_allclose(g_ours, g_ref, rtol=1e-5, atol=1e-5)
    with layers.depthwise_impl("conv"):  # the export path keeps the plain Conv
        assert _conv_inputs(lambda x, w: layers.small_map_conv(
            x, w, (stride, stride), padding, dimension_numbers=dn), x, w) == [(shape[1:3], padding)]


def test_small_map_conv_is_batch_invariant():
    """Each sample's output and input gradient are bitwise the same whether the batch is run
    whole or in halves: what lets a sharded step match the 1-device step (tests/test_train.py)."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(8, 2, 3, 64)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 3, 64, 64)) * 0.05, jnp.float32)
    dy = jnp.asarray(rng.normal(size=(8, 2, 3, 64)), jnp.float32)

    @jax.jit
    def f(x, dy):
        with layers.depthwise_impl("shifted"):
            y, vjp = jax.vjp(lambda x: layers.small_map_conv(
                x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")), x)
        return y, vjp(dy)[0]

    whole = f(x, dy)
    halves = [f(x[i:i + 4], dy[i:i + 4]) for i in (0, 4)]
    for j in range(2):
        np.testing.assert_array_equal(np.concatenate([h[j] for h in halves]), whole[j])
