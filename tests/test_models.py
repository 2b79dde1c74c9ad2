"""borejax.models: parity with the official PyTorch nets (golden fixtures), shapes, modes, errors."""

import functools

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
from tests.marks import group, slow

# Two groups beside the module's own, each sharing one compiled run: three work units for the
# two workers.
GOLDEN_RUN_GROUP = group("models_golden_depthnet")
SMALL_RUN_GROUP = group("models_small_depthnet")
UNUSED_DECODER_PARAMS = 284_904  # decoder.globalattentions.4: built by the official code, never used


def nhwc(a):
    return np.transpose(a, (0, 2, 3, 1))


def rel_err(actual, ref):
    ref = np.asarray(ref)
    return float(np.max(np.abs(np.asarray(actual) - ref)) / np.max(np.abs(ref)))


def n_params(variables):
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"]))


# --- DepthNet parity ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def depth_golden(golden_depthnet):
    return golden_depthnet.data


@pytest.fixture(scope="module")
def depth_vars(golden_depthnet):
    return golden_depthnet.variables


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
def pose_golden(golden_posenet):
    return golden_posenet.data


@pytest.fixture(scope="module")
def pose_vars(golden_posenet):
    return golden_posenet.variables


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


# The fast tier traces the paper's encoder; the larger published ones are slow.
@pytest.mark.parametrize("name", ["mpvit_tiny"] + [pytest.param(n, marks=slow())
                                                   for n in ("mpvit_xsmall", "mpvit_small", "mpvit_base")])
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


def test_init_variables_draws_what_the_layers_declare():
    """Every kernel of init_variables and of module.init (the layers' declared initialisers) has
    the same LeCun scale and truncation; biases, scales and statistics agree exactly."""
    x = jnp.zeros((1, 64, 64, 3))
    fast = flax.traverse_util.flatten_dict(init_variables(PoseNet(), 3, x, x))
    declared = flax.traverse_util.flatten_dict(jax.jit(PoseNet().init)(jax.random.PRNGKey(3), x, x))
    assert fast.keys() == declared.keys()
    for path, a in fast.items():
        b = np.asarray(declared[path])
        if path[-1] != "kernel":
            np.testing.assert_array_equal(a, b)
            continue
        bound = 2 / np.sqrt(np.prod(a.shape[:-1])) / 0.8796
        assert np.abs(a).max() <= bound and np.abs(b).max() <= bound * (1 + 1e-6)
        if a.size >= 10_000:
            assert abs(float(np.std(a)) / float(np.std(b)) - 1) < 0.05, path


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


def test_activations_and_normalize():
    x = jnp.linspace(-5, 5, 101)
    np.testing.assert_allclose(layers.hardswish(x), x * np.clip(x + 3, 0, 6) / 6, atol=1e-6)
    np.testing.assert_allclose(layers.gelu(jnp.asarray([1.0])), [0.8413447], atol=1e-6)  # erf, not tanh
    img = jnp.full((1, 2, 2, 3), 0.5)
    expected = (0.5 - np.array(layers.IMAGENET_MEAN)) / np.array(layers.IMAGENET_STD)
    np.testing.assert_allclose(normalize_image(img)[0, 0, 0], expected, rtol=1e-6)


# --- op sets -----------------------------------------------------------------------------------


def _grouped_convs_and_custom_vjps(f, *args) -> tuple[int, int]:
    """(grouped convs, custom-VJP calls) in f's jaxpr, nested jaxprs included."""
    counts = [0, 0]

    def walk(jaxpr):
        for e in jaxpr.eqns:
            if e.primitive.name == "conv_general_dilated" and e.params["feature_group_count"] > 1:
                counts[0] += 1
            if "custom_vjp" in e.primitive.name:
                counts[1] += 1
            for v in e.params.values():
                inner = getattr(v, "jaxpr", v)
                if hasattr(inner, "eqns"):
                    walk(inner)
    walk(jax.make_jaxpr(f)(*args).jaxpr)
    return tuple(counts)


@slow()  # two whole networks, traced and compiled on both op sets
def test_op_sets_run_the_same_networks():
    """DepthNet and PoseNet on the CPU and plain op sets: the same variables, outputs and
    gradients in training mode; the plain trace has grouped convs and no written-out VJP, the CPU
    trace the reverse (the op set is what differs, nothing global)."""
    from borejax.ops import CPU, PLAIN

    x = jax.random.normal(jax.random.PRNGKey(0), (2, 64, 64, 3))
    y = jax.random.normal(jax.random.PRNGKey(1), (2, 64, 64, 3))
    cases = [(lambda o: DepthNet(encoder="mpvit_micro", ops=o), (x,)), (lambda o: PoseNet(ops=o), (x, y))]
    for make, inputs in cases:
        variables = init_variables(make(PLAIN), 0, *inputs)
        assert jax.tree.map(np.shape, variables) == jax.tree.map(np.shape, init_variables(make(CPU), 0, *inputs))

        def loss(p, *inputs, net):
            out, upd = net.apply({"params": p, "batch_stats": variables["batch_stats"]}, *inputs, train=True,
                                 mutable=["batch_stats"])
            return jnp.sum(jnp.sin(10 * out)), (out, upd)

        res = {o.name: jax.jit(jax.grad(functools.partial(loss, net=make(o)), (0, 1), has_aux=True))(
            variables["params"], *inputs) for o in (CPU, PLAIN)}
        (g_cpu, (out_cpu, upd_cpu)), (g_plain, (out_plain, upd_plain)) = res["cpu"], res["plain"]
        np.testing.assert_allclose(out_cpu, out_plain, rtol=1e-4, atol=1e-5)
        for a, b in zip(jax.tree.leaves((g_cpu, upd_cpu)), jax.tree.leaves((g_plain, upd_plain))):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4 * max(1.0, float(np.abs(b).max())))
        plain_counts = _grouped_convs_and_custom_vjps(lambda *a: make(PLAIN).apply(variables, *a, train=True,
                                                                                    mutable=["batch_stats"]), *inputs)
        cpu_counts = _grouped_convs_and_custom_vjps(lambda *a: make(CPU).apply(variables, *a, train=True,
                                                                                mutable=["batch_stats"]), *inputs)
        assert plain_counts[1] == 0 and cpu_counts[1] > 0 and cpu_counts[0] == 0
        assert plain_counts[0] > 0 or make is cases[1][0]  # ResNet18 has no grouped conv
