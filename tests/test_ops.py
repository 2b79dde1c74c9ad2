"""borejax.ops: every fast CPU op against its plain reference — one jitted harness — plus the
kernels' own edge cases (tied maxima, small maps, batch invariance, exactness)."""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from borejax import ops
from borejax.models import layers
from borejax.ops import CPU, PLAIN, cpu, plain
from tests.marks import slow

NHWC = ("NHWC", "HWIO", "NHWC")


def _normal(key, shape, scale=1.0):
    # numpy, not jax.random: an eager jax.random call compiles a program per shape.
    return jnp.asarray(scale * np.random.default_rng(key).standard_normal(shape), jnp.float32)


@dataclasses.dataclass(frozen=True)
class Case:
    """One call of an op: `call(op_set)` → a function of `args` (arrays), all differentiable."""

    id: str
    call: object
    args: tuple


def _dw(k, s, mult, size, bias=True, c=4):
    args = (_normal(0, (2, *size, c)), _normal(1, (k, k, 1, c * mult), 1 / k))
    args += (_normal(2, (c * mult,)),) if bias else ()
    return Case(f"depthwise-k{k}-s{s}-m{mult}-{size[0]}x{size[1]}" + ("" if bias else "-nobias"),
                lambda o: lambda x, w, b=None: o.depthwise(x, w, b, s, k // 2), args)


def _pw(s, bias=True):
    args = (_normal(0, (2, 7, 5, 4)), _normal(1, (1, 1, 4, 6), 0.5)) + ((_normal(2, (6,)),) if bias else ())
    return Case(f"pointwise-s{s}" + ("" if bias else "-nobias"), lambda o: lambda x, w, b=None: o.pointwise(x, w, b, s),
                args)


def _dense(shape, bias=True):
    args = (_normal(0, shape), _normal(1, (shape[-1], 6), 0.5)) + ((_normal(2, (6,)),) if bias else ())
    return Case(f"dense-{len(shape)}d" + ("" if bias else "-nobias"), lambda o: lambda x, w, b=None: o.dense(x, w, b),
                args)


def _bn(shape):
    args = (_normal(0, shape, 2.0) + 1, 1 + _normal(1, shape[-1:], 0.3), _normal(2, shape[-1:], 0.3))
    return Case("batch_norm-" + "x".join(map(str, shape)), lambda o: lambda x, g, b: o.batch_norm(x, g, b, 1e-5), args)


def _pool(size):
    return Case(f"max_pool-{size[0]}x{size[1]}", lambda o: o.max_pool, (_normal(0, (3, *size, 5)),))


def _conv(shape, k, s, p):
    args = (_normal(0, shape), _normal(1, (k, k, shape[-1], 5), 1 / np.sqrt(k * k * shape[-1])))
    return Case(f"conv-{shape[1]}x{shape[2]}-k{k}-s{s}",
                lambda o: lambda x, w: o.conv(x, w, (s, s), ((p, p), (p, p)), dimension_numbers=NHWC), args)


def _sce():
    args = (_normal(0, (2, 6, 7, 4)), _normal(1, (3, 3, 1, 8), 0.3), _normal(2, (8,)),
            _normal(3, (1, 1, 8, 5), 0.3), _normal(4, (5,)))
    return Case("expand_pointwise", lambda o: o.expand_pointwise, args)


def _crpe():
    widths, windows = (4, 6, 6), (3, 5, 7)
    x = _normal(0, (2, 7, 9, sum(widths)))
    kernels = tuple(_normal(1 + i, (k, k, 1, c), 1 / k) for i, (k, c) in enumerate(zip(windows, widths)))
    biases = tuple(_normal(5 + i, (c,)) for i, c in enumerate(widths))
    return Case("split_depthwise", lambda o: lambda x, *kb: o.split_depthwise(x, kb[:3], kb[3:]),
                (x, *kernels, *biases))


CASES = [
    _dw(3, 1, 1, (12, 10)), _dw(3, 2, 1, (12, 10)), _dw(3, 2, 1, (11, 9)), _dw(7, 1, 1, (12, 10)),
    _dw(5, 2, 1, (9, 12)), _dw(3, 1, 2, (12, 10)), _dw(3, 1, 2, (6, 13)), _dw(3, 1, 1, (8, 8), bias=False),
    _pw(1), _pw(2), _pw(1, bias=False),
    _dense((2, 7, 5, 4)), _dense((16, 8)), _dense((16, 8), bias=False),
    _bn((3, 6, 10, 5)), _bn((2, 4, 7, 3)), _bn((16, 8)),
    _pool((8, 10)), _pool((7, 9)), _pool((2, 2)),
    _conv((3, 2, 3, 16), 3, 1, 1), _conv((2, 4, 6, 8), 3, 2, 1), _conv((2, 4, 6, 8), 1, 2, 0),
    _conv((2, 8, 8, 4), 3, 1, 1),
    _sce(), _crpe(),
]


def _op_name(case_id: str) -> str:
    return case_id.split("-")[0]


# Eager calls dispatch op by op, compiling every primitive of the fast kernel for each new shape
# (a 7x7 shifted sum: 49 slices and their transposes), so each op with a kernel of its own runs
# eagerly in its first case, and every case under jit, with and without a fused producer. The two
# compositions (their CPU bodies call depthwise and pointwise) run under jit only. Each op's first
# case is in the fast tier (`-m "not slow"`), its other shapes in the slow one.
COMPOSED = {"expand_pointwise", "split_depthwise"}
FIRST = {next(c.id for c in CASES if _op_name(c.id) == name) for name in {_op_name(c.id) for c in CASES}}
EAGER = {i for i in FIRST if _op_name(i) not in COMPOSED}


def _first_fast(cases):
    """pytest params: each op's first case in the fast tier, its other shapes in the slow one."""
    return [pytest.param(c, id=c.id, marks=() if c.id in FIRST else slow()) for c in cases]


def test_every_op_has_cases():
    fields = {f.name for f in dataclasses.fields(ops.Ops)} - {"name"}
    assert {_op_name(c.id) for c in CASES} == fields and set(map(_op_name, EAGER)) == fields - COMPOSED


def _loss(f, weights):
    """Σ sin(outputs)·weights: a consumer after the op, with cotangents that differ per element."""
    def loss(*args):
        return sum(jnp.sum(jnp.sin(y) * w) for y, w in zip(jax.tree.leaves(f(*args)), weights))
    return loss


def _assert_trees_close(a, b, tol):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert x.shape == y.shape and x.dtype == y.dtype
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=tol * max(1.0, float(jnp.max(jnp.abs(y)))))


@pytest.mark.parametrize("case", _first_fast(CASES))
def test_fast_op_matches_reference(case):
    """Shapes and dtypes, values and gradients of every argument: under jit with the op first
    (its inputs the program's parameters), eagerly for each op's first case (`EAGER`), and under
    jit with a fused element-wise producer feeding the op (the case that hid the max-pool bug);
    a consumer after it each time."""
    fast, ref = case.call(CPU), case.call(PLAIN)
    shapes = jax.eval_shape(ref, *case.args)
    assert jax.tree.map(lambda a: (a.shape, a.dtype), jax.eval_shape(fast, *case.args)) == \
        jax.tree.map(lambda a: (a.shape, a.dtype), shapes)
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(shapes))
    weights = [_normal(9, a.shape) for a in jax.tree.leaves(shapes)]
    argnums = tuple(range(len(case.args)))

    def value_and_grads(f):
        return lambda *args: (f(*args), jax.grad(_loss(f, weights), argnums)(*args))

    # the op first in the program (values and gradients in one: no producer to fuse); and eagerly
    for wrap in (jax.jit,) + ((lambda f: f,) if case.id in EAGER else ()):
        (y_fast, g_fast), (y_ref, g_ref) = (wrap(value_and_grads(f))(*case.args) for f in (fast, ref))
        _assert_trees_close(y_fast, y_ref, 1e-5)
        _assert_trees_close(g_fast, g_ref, 2e-5)

    # under jit, with relu(2x + 0.5) computed inside the same program (it has exact ties at 0)
    def fused(f):
        return lambda x, *rest: f(jax.nn.relu(2.0 * x + 0.5), *rest)

    for f in (fast, ref):
        assert jax.tree.structure(jax.jit(fused(f))(*case.args)) == jax.tree.structure(shapes)
    _assert_trees_close(jax.jit(fused(fast))(*case.args), jax.jit(fused(ref))(*case.args), 1e-5)
    g_fast = jax.jit(jax.grad(_loss(fused(fast), weights), argnums))(*case.args)
    g_ref = jax.jit(jax.grad(_loss(fused(ref), weights), argnums))(*case.args)
    _assert_trees_close(g_fast, g_ref, 2e-5)
    # the producer's gradient reaches the input (a winner lost in the pool's backward would not)
    _assert_trees_close(jnp.sum(g_fast[0]), jnp.sum(g_ref[0]), 2e-5)


# distinct values 0.05 apart: a finite-difference step of 1e-2 moves no window's maximum
_DISTINCT = jnp.asarray(np.random.default_rng(6).permutation(3 * 4 * 6 * 5).reshape(3, 4, 6, 5) * 0.05, jnp.float32)


@pytest.mark.parametrize("case", _first_fast([c for c in CASES if not c.id.startswith("max_pool")])
                         + [pytest.param(Case("max_pool-distinct", lambda o: o.max_pool, (_DISTINCT,)),
                                         id="max_pool-distinct")])
def test_gradients_numerically(case):
    """The CPU op set's written-out gradients against finite differences (float32: loose
    tolerances). PLAIN's are lax's autodiff, and the harness above holds CPU's to them."""
    f = case.call(CPU)
    weights = [_normal(9, a.shape) for a in jax.tree.leaves(jax.eval_shape(f, *case.args))]
    check_grads(jax.jit(_loss(f, weights)), case.args, order=1, modes=("rev",), eps=1e-2, atol=5e-2, rtol=5e-2)


@pytest.mark.parametrize("shape", [(2, 5, 7, 24), (16, 3), (2, 4, 6, 9)])
def test_sum_rows_matches_sum(shape):
    t = _normal(0, shape)
    np.testing.assert_allclose(jax.jit(cpu.sum_rows)(t), plain.sum_rows(t), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(jax.jit(lambda t: cpu.sum_rows(jnp.exp(t)))(t), plain.sum_rows(jnp.exp(t)),
                               rtol=1e-5, atol=1e-5)


def test_for_backend():
    assert ops.for_backend(False) is PLAIN
    assert ops.for_backend() is (CPU if jax.default_backend() == "cpu" else PLAIN)
    assert ops.for_backend(True) is ops.for_backend()
    assert hash(CPU) != hash(PLAIN) and CPU != PLAIN and repr(CPU) == "Ops('cpu')"


# --- layers over both op sets (moved from tests/test_models.py) ---------------------------------


def _assert_impls_agree(make, x, param_atol):
    """Outputs and gradients of the layer `make(ops)` (non-zero parameters) on the CPU op set
    (written-out VJPs) and on the plain one (single XLA conv / dot ops with autodiff): the
    layer's wiring of its variables and options into the op, at one shape (the op's shapes are
    the harness's)."""
    leaves, tree = jax.tree.flatten(jax.eval_shape(make(PLAIN).init, jax.random.PRNGKey(1), x))
    # numpy draws at the initialiser's scale (1/√fan-in), shifted off zero (a non-zero bias)
    variables = tree.unflatten([_normal(10 + i, a.shape, 1 / np.sqrt(np.prod(a.shape[:-1])) if a.ndim > 1 else 0.3)
                                + 0.1 for i, a in enumerate(leaves)])
    ct = _normal(2, jax.eval_shape(make(PLAIN).apply, variables, x).shape)

    out = {}
    for op_set in (CPU, PLAIN):
        layer = make(op_set)

        def loss(v, x):
            return jnp.sum(jnp.sin(layer.apply(v, x)) * ct)

        out[op_set.name] = jax.jit(layer.apply)(variables, x), jax.jit(jax.grad(loss, (0, 1)))(variables, x)
    (y_s, (gv_s, gx_s)), (y_c, (gv_c, gx_c)) = out["cpu"], out["plain"]
    np.testing.assert_allclose(y_s, y_c, atol=1e-5)
    np.testing.assert_allclose(gx_s, gx_c, atol=1e-5)
    assert jax.tree.structure(gv_s) == jax.tree.structure(gv_c)
    for a, b in zip(jax.tree.leaves(gv_s), jax.tree.leaves(gv_c)):
        np.testing.assert_allclose(a, b, atol=param_atol, rtol=1e-5)


@pytest.mark.parametrize("make", [lambda o: layers.PointwiseConv(6, 2, ops=o), lambda o: layers.Dense(6, ops=o)],
                         ids=["pointwise-stride2", "dense"])
def test_dense_vjp_matches_autodiff(make):
    """1x1 convs and Dense layers: `cpu.dense`'s VJP against XLA's conv / dot."""
    _assert_impls_agree(make, _normal(0, (2, 7, 5, 4)), 1e-5)


def test_batch_norm_train_matches_flax():
    """`BatchNormTrain` (what training uses) against nn.BatchNorm: same variables, output,
    running mean and gradients of params and input, and PyTorch's running variance (the unbiased
    batch variance); on the CPU op set and on the plain one; and the CPU VJP of the returned
    statistics against autodiff of the same formulas. One shape: the op's others (sum_rows's
    column groups of 7 and its 2-D path) are the harness's."""
    shape = (3, 6, 10, 5)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=shape).astype(np.float32) * 2 + 1)
    w = jnp.asarray(rng.normal(size=shape).astype(np.float32))
    ref = nn.BatchNorm(use_running_average=False, momentum=layers.BN_MOMENTUM, epsilon=layers.BN_EPS)
    new = layers.BatchNormTrain(ops=CPU)
    v = ref.init(jax.random.PRNGKey(0), x)
    assert jax.tree.structure(v) == jax.tree.structure(jax.eval_shape(new.init, jax.random.PRNGKey(0), x))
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
    plain_run = run(layers.BatchNormTrain(ops=PLAIN))
    for (gp_n, gx_n), (y_n, u_n) in (run(new), plain_run):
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
    np.testing.assert_allclose(jax.grad(stats_loss(lambda x: cpu.batch_norm(x, ones, zeros, 1e-5)))(x),
                               jax.grad(stats_loss(by_formula))(x), rtol=1e-5, atol=1e-5)


def test_depthwise_impls_agree():
    """The DepthwiseConv layer on the shifted sum and its hand-written VJP (kernel and bias)
    against XLA's grouped conv and its autodiff, with its window, stride and multiplier off
    their defaults (the op's other shapes are the harness's); and its check on the multiplier."""
    x = _normal(0, (2, 12, 10, 4))
    _assert_impls_agree(lambda o: layers.DepthwiseConv(4 * 2, 5, 2, ops=o), x, 1e-4)
    with pytest.raises(ValueError, match="not a multiple of 4 inputs"):
        layers.DepthwiseConv(6, 5, 2, ops=CPU).init(jax.random.PRNGKey(0), x)


@pytest.mark.parametrize("size", [(8, 10), (7, 9), (2, 2)])
def test_max_pool_vjp_matches_autodiff(size):
    """`cpu.max_pool` and its written-out VJP against nn.max_pool and autodiff, on values drawn
    from 4 levels so that windows hold tied maxima (after ReLU most do), and at odd sizes where
    the last window hangs over the padding."""
    x = jnp.asarray(np.random.default_rng(1).integers(0, 4, (3, *size, 5)).astype(np.float32))
    w = _normal(2, (3, (size[0] + 1) // 2, (size[1] + 1) // 2, 5))

    def ref(x):
        return nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))

    np.testing.assert_array_equal(cpu.max_pool(x), ref(x))
    np.testing.assert_array_equal(PLAIN.max_pool(x), ref(x))
    g_new = jax.grad(lambda x: jnp.sum(cpu.max_pool(x) * w))(x)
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
    x, k, w = _normal(0, (2, 32, 48, 6)), _normal(1, (7, 7, 6, 16), 0.1), _normal(2, (2, 8, 12, 16))

    def stem(k, pool):
        y = jax.lax.conv_general_dilated(x, k, (2, 2), ((3, 3), (3, 3)), dimension_numbers=NHWC)
        y, _, _ = cpu.batch_norm(y, jnp.ones(16), jnp.zeros(16), 1e-5)
        return jnp.sum(pool(jax.nn.relu(y)) * w)

    grad = jax.jit(jax.grad(stem), static_argnums=1)
    g_new, g_ref = grad(k, CPU.max_pool), grad(k, PLAIN.max_pool)
    np.testing.assert_allclose(g_new, g_ref, rtol=1e-4, atol=1e-5 * float(jnp.max(jnp.abs(g_ref))))


def test_materialized_is_exact():
    """The identity matmul that makes XLA store the depthwise cotangent returns it unchanged,
    over a wide range of magnitudes (a matmul that rounded or flushed would differ)."""
    rng = np.random.default_rng(3)
    t = rng.normal(size=(2, 5, 7, 24)) * 10.0 ** rng.integers(-30, 30, size=(2, 5, 7, 24))
    t = jnp.asarray(t.astype(np.float32))
    np.testing.assert_array_equal(jax.jit(cpu._materialized)(t), t)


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
    gradients, only where meant, and not on the plain (export) op set."""
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    # unit-variance outputs, so that sin() below does not amplify rounding
    w = jnp.asarray(rng.normal(size=(k, k, shape[3], 5)) / np.sqrt(k * k * shape[3]), jnp.float32)
    dn = jax.lax.conv_dimension_numbers(shape, w.shape, NHWC)
    padding = ((pad, pad), (pad, pad))

    def ref(x, w):
        return jax.lax.conv_general_dilated(x, w, (stride, stride), padding, dimension_numbers=dn)

    def ours(x, w):
        return CPU.conv(x, w, (stride, stride), padding, dimension_numbers=dn)

    assert _conv_inputs(ours, x, w) == [(widened or shape[1:3], padding)]
    assert ours(x, w).shape == ref(x, w).shape
    np.testing.assert_allclose(ours(x, w), ref(x, w), rtol=1e-6, atol=1e-6)
    loss = lambda f: lambda x, w: jnp.sum(jnp.sin(f(x, w)))  # noqa: E731
    for g_ours, g_ref in zip(jax.grad(loss(ours), (0, 1))(x, w), jax.grad(loss(ref), (0, 1))(x, w)):
        np.testing.assert_allclose(g_ours, g_ref, rtol=1e-5, atol=1e-5)
    # the export's op set keeps the plain Conv
    assert _conv_inputs(lambda x, w: PLAIN.conv(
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
        y, vjp = jax.vjp(lambda x: CPU.conv(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=NHWC), x)
        return y, vjp(dy)[0]

    whole = f(x, dy)
    halves = [f(x[i:i + 4], dy[i:i + 4]) for i in (0, 4)]
    for j in range(2):
        np.testing.assert_array_equal(np.concatenate([h[j] for h in halves]), whole[j])
