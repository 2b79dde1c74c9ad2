"""ONNX export: opset 17, TensorRT-parseable ops, ONNX Runtime parity with JAX (static and dynamic
batch), the fp16 copy, and the official PyTorch outputs reproduced from the golden weights.

Two exports for the module (each jax2onnx trace of the full network is the slow part): the golden
weights at the fixture's 256x320 with a static batch, and random weights at 64x96 with a dynamic
batch through the CLI. The graph passes are tested on small graphs of their own.
"""

from __future__ import annotations

import collections
import json
import pathlib

import jax
import jax.numpy as jnp
import flax
import flax.linen as nn
import numpy as np
import onnx
import pytest

from borejax.export import graph as graph_opt
from borejax.export import onnx as bx_onnx
from borejax.infer import depth_forward
from borejax.models import DepthNet
from borejax.models.layers import IMAGENET_MEAN, IMAGENET_STD, ConvBN, batch_norm, conv, hardswish
from tests.marks import slow
from tests.test_infer import BATCH, ENCODER, H, W

ROOT = pathlib.Path(__file__).resolve().parents[1]
# Each whole DepthNet export (trace, clean-up, parity run) is in the slow tier, a group of its
# own so that the two run on two workers; the small graphs below keep the module in the fast one.
GOLDEN_GROUP = slow("export_golden")
DYNAMIC_GROUP = slow("export_dynamic")


def _export_cli():
    from borejax.tools import export_onnx

    return export_onnx.main


def _dims(value_info) -> list:
    return [d.dim_param or d.dim_value for d in value_info.type.tensor_type.shape.dim]


# ---------------------------------------------------------------------------------------------
# golden: official PyTorch outputs from ONNX Runtime


def _convert_cli():
    from borejax.tools import convert_checkpoint

    return convert_checkpoint.main


@pytest.fixture(scope="module")
def golden_export(golden, tmp_path_factory):
    """The deployment path end to end: official state dict → tools/convert_checkpoint.py →
    tools/export_onnx.py (static batch, the fixture's 256x320)."""
    g = golden("depthnet_tiny_256x320.npz")
    root = tmp_path_factory.mktemp("golden")
    state = {k[len("state_dict/"):]: v for k, v in g.items() if k.startswith("state_dict/")}
    np.savez(root / "depthnet_state_dict.npz", **state)
    assert _convert_cli()(["--input", str(root / "depthnet_state_dict.npz"), "--output", str(root / "ckpt"),
                           "--model", "depthnet"]) == 0
    out = root / "depthnet_256x320.onnx"
    rep = root / "report.json"
    assert _export_cli()(["--checkpoint", str(root / "ckpt"), "--height", "256", "--width", "320",
                          "--output", str(out), "--report", str(rep)]) == 0
    return g, out, json.loads(rep.read_text())


@GOLDEN_GROUP
def test_golden_weights_reproduce_pytorch_depth_in_onnxruntime(golden_export):
    g, path, report = golden_export
    x = g["input"].astype(np.float64)  # (1, 3, 256, 320), already ImageNet-normalised
    mean = np.asarray(IMAGENET_MEAN).reshape(1, 3, 1, 1)
    std = np.asarray(IMAGENET_STD).reshape(1, 3, 1, 1)
    image = (x * std + mean).astype(np.float32)  # the graph normalises again inside
    depth = bx_onnx.run_onnx(path, image, threads=2)
    ref = g["depth"]
    assert depth.shape == ref.shape == (1, 1, 256, 320)
    # README: an independent float32 implementation agrees to ~2.4e-7 of max |depth|.
    assert np.abs(depth - ref).max() / np.abs(ref).max() < 2e-6
    # Logits (the sensitive check: std ~0.007) recovered from depth in float64. Inverting the
    # sigmoid multiplies depth's float32 rounding (~1.5e-8 at depth 0.2) by ~10 — about 1.5e-7
    # absolute — on top of the model's own ~2.6e-6 of max |logits|.
    disp = 1.0 / depth.astype(np.float64)
    s = (disp - 0.01) / 10.0
    logits = np.log(s / (1.0 - s))
    ref_logits = g["disp_logits"].astype(np.float64)
    scale = np.abs(ref_logits).max()
    assert np.abs(logits - ref_logits).max() < 1e-5 * scale + 5e-7
    np.testing.assert_allclose(np.corrcoef(logits.ravel(), ref_logits.ravel())[0, 1], 1.0, atol=1e-6)
    assert report["parity"]["max_rel"] <= 1e-4


@GOLDEN_GROUP
def test_static_export_is_opset17_trt_parseable_and_self_contained(golden_export):
    _, path, report = golden_export
    m = onnx.load(str(path))
    onnx.checker.check_model(m, full_check=True)
    assert [o.version for o in m.opset_import if o.domain in ("", "ai.onnx")] == [17]
    assert {n.op_type for n in m.graph.node} <= bx_onnx.tensorrt_ops()
    assert bx_onnx.check_tensorrt_compat(m) == []
    assert [i.name for i in m.graph.input] == ["image"] and [o.name for o in m.graph.output] == ["depth"]
    assert _dims(m.graph.input[0]) == [1, 3, 256, 320] and _dims(m.graph.output[0]) == [1, 1, 256, 320]
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in m.graph.initializer)
    # The clean-up ran: BatchNorms folded into convs, no Transpose pairs around every conv.
    ops, traced = report["op_counts"], report["op_counts_traced"]
    assert traced["BatchNormalization"] > 0 and "BatchNormalization" not in ops
    assert ops["Transpose"] < 0.7 * traced["Transpose"]
    producer = {o: n for n in m.graph.node for o in n.output}
    assert not [n for n in m.graph.node if n.op_type == "Transpose" and n.input[0] in producer
                and producer[n.input[0]].op_type == "Transpose"], "adjacent Transpose pair left"
    # Fusions: LayerNormalization, HardSwish, GELU in the fusable Div/Erf form, no Einsum.
    assert ops["LayerNormalization"] == 46 and ops["HardSwish"] == 25 and "Einsum" not in ops
    assert ops["Erf"] == 32 and "Clip" not in ops
    # The decoder's literal upsampling / reflection padding became Resize / Pad (checked exact).
    assert ops["Resize"] == 5 and ops["Pad"] == 6  # 5 upconvs + the disparity conv
    # Each of the 23 conv position encodings is one 7x7 depthwise Conv, not Slice/Conv/Concat per
    # window, and each of the 9 SCE blocks two 3x3 ones (the golden parity above checks that the
    # rearranged kernels are exact).
    inits = {t.name: t for t in m.graph.initializer}
    depthwise = collections.Counter(tuple(inits[n.input[1]].dims[2:]) for n in m.graph.node
                                    if n.op_type == "Conv" and inits[n.input[1]].dims[1] == 1)
    assert depthwise == {(7, 7): 23, (3, 3): 56} and "Slice" not in ops, (depthwise, ops)
    assert not list(path.parent.glob(".*")), "temporary files left behind"


# ---------------------------------------------------------------------------------------------
# CLI, dynamic batch, fp16


@pytest.fixture(scope="module")
def dynamic_export(tmp_path_factory, micro_checkpoint):
    root = tmp_path_factory.mktemp("export")
    ckpt = micro_checkpoint
    out = root / "depthnet_dyn.onnx"
    rep = root / "report.json"
    rc = _export_cli()(["--checkpoint", str(ckpt), "--height", str(H), "--width", str(W), "--output", str(out),
                        "--dynamic-batch", "--fp16", "--report", str(rep)])
    assert rc == 0
    return ckpt, out, json.loads(rep.read_text())


@DYNAMIC_GROUP
def test_dynamic_batch_export_matches_jax(dynamic_export):
    from borejax import checkpoint

    ckpt, path, report = dynamic_export
    m = onnx.load(str(path))
    assert _dims(m.graph.input[0])[1:] == [3, H, W] and isinstance(_dims(m.graph.input[0])[0], str)
    assert _dims(m.graph.output[0])[0] == _dims(m.graph.input[0])[0]
    assert bx_onnx.check_tensorrt_compat(m) == []
    assert [o.version for o in m.opset_import if o.domain in ("", "ai.onnx")] == [17]
    # No run-time shape arithmetic is left, so the decoder's patterns fused as in a static graph.
    ops = graph_opt.op_counts(m)
    assert not {"Shape", "Range", "Squeeze", "Unsqueeze"} & set(ops), ops
    # and the SCE blocks need no channel Gather (their multiplier-2 convs are split in two).
    assert ops["Resize"] == 5 and ops["Pad"] == 6 and "Gather" not in ops, ops
    variables, _ = checkpoint.load_variables(ckpt)
    # and the tokens' dense layers and each factorised attention's two products are MatMuls
    # (broadcast over the symbolic batch), not Einsums (138 for mpvit_tiny: 92 dense + 2·23).
    dense = [k for k, a in flax.traverse_util.flatten_dict(variables["params"]).items()
             if k[-1] == "kernel" and a.ndim == 2]
    attentions = [k for k in dense if k[-2] == "qkv"]
    assert "Einsum" not in ops and ops["MatMul"] == len(dense) + 2 * len(attentions) > 0, ops
    rng = np.random.default_rng(7)
    image = rng.uniform(0, 1, (BATCH, 3, H, W)).astype(np.float32)
    model = DepthNet(encoder=ENCODER)
    ref = np.asarray(depth_forward()(model, variables, image.transpose(0, 2, 3, 1))).transpose(0, 3, 1, 2)
    depth = bx_onnx.run_onnx(path, image)
    assert bx_onnx.relative_error(depth, ref)["max_rel"] <= 1e-4
    # The batch really is free: 3 images at once equal 3 single-image runs.
    image3 = rng.uniform(0, 1, (3, 3, H, W)).astype(np.float32)
    batched = bx_onnx.run_onnx(path, image3)
    single = np.concatenate([bx_onnx.run_onnx(path, image3[k:k + 1]) for k in range(3)])
    np.testing.assert_allclose(batched, single, rtol=1e-5)
    assert report["dynamic_batch"] and report["parity"]["max_rel"] <= 1e-4


@DYNAMIC_GROUP
def test_fp16_copy_keeps_float32_io_and_reports_error(dynamic_export):
    _, path, report = dynamic_export
    p16 = path.with_name(path.stem + "_fp16.onnx")
    assert report["fp16_output"] == str(p16)
    m16 = onnx.load(str(p16))
    assert m16.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert m16.graph.output[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert any(t.data_type == onnx.TensorProto.FLOAT16 for t in m16.graph.initializer)
    assert bx_onnx.check_tensorrt_compat(m16) == []
    image = np.random.default_rng(1).uniform(0, 1, (2, 3, H, W)).astype(np.float32)
    err = bx_onnx.relative_error(bx_onnx.run_onnx(p16, image), bx_onnx.run_onnx(path, image))
    assert 0 < err["max_rel"] < 2e-2
    assert 0 < report["fp16_vs_fp32"]["max_rel"] < 2e-2
    assert p16.stat().st_size < 0.6 * path.stat().st_size


@DYNAMIC_GROUP
def test_cli_rejects_bad_arguments_and_writes_nothing(dynamic_export, tmp_path, capsys):
    ckpt = dynamic_export[0]
    main = _export_cli()
    out = tmp_path / "x.onnx"
    assert main(["--checkpoint", str(ckpt), "--height", "50", "--width", "64", "--output", str(out)]) != 0
    assert "--height 50" in capsys.readouterr().err
    assert main(["--checkpoint", str(tmp_path / "none"), "--height", "64", "--width", "64", "--output", str(out)]) != 0
    assert "none" in capsys.readouterr().err
    assert main(["--checkpoint", str(ckpt), "--height", "64", "--width", "64", "--output", str(tmp_path / "x.txt")]) != 0
    assert ".onnx" in capsys.readouterr().err
    assert main(["--checkpoint", str(ckpt), "--height", "64", "--width", "64",
                 "--output", str(tmp_path / "missing" / "x.onnx")]) != 0
    assert "does not exist" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------
# graph passes and checks on small graphs


class _Block(nn.Module):
    @nn.compact
    def __call__(self, x):
        x = ConvBN(8, 3, 2, 1, act=hardswish, name="stem")(x)
        f = conv(16, 3, groups=8, use_bias=False, name="dw")(x)  # depthwise, channel multiplier 2
        f = hardswish(batch_norm(False, name="bn")(f))
        f = nn.Conv(8, (1, 1), name="pw")(f)
        return jax.nn.elu(x + f)


def _perturbed(net: nn.Module, x: np.ndarray, noise) -> dict:
    """`net`'s variables plus `noise(rng, shape)` (non-trivial BatchNorm statistics too). Jitted
    init and numpy noise: eager calls compile every op for every new shape."""
    rng = np.random.default_rng(1)
    variables = jax.jit(net.init)(jax.random.PRNGKey(0), jnp.asarray(x))
    return jax.tree.map(lambda a: np.asarray(a + noise(rng, a.shape), np.float32), variables)


def _with_layout_noise(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy with an NCHW → NHWC → NCHW Transpose pair after every Conv: the layout noise that
    jax2onnx leaves around DepthNet's convs (its own passes clean a graph this small)."""
    from onnx import helper

    noisy = onnx.ModelProto()
    noisy.CopyFrom(model)
    nodes = []
    for n in noisy.graph.node:
        nodes.append(n)
        if n.op_type == "Conv":
            out = n.output[0]
            n.output[0] = out + "_nchw"
            nodes += [helper.make_node("Transpose", [out + "_nchw"], [out + "_nhwc"], perm=[0, 2, 3, 1]),
                      helper.make_node("Transpose", [out + "_nhwc"], [out], perm=[0, 3, 1, 2])]
    del noisy.graph.node[:]
    noisy.graph.node.extend(nodes)
    return noisy


def test_graph_passes_are_exact_and_remove_layout_noise():
    net = _Block()
    x = np.random.default_rng(0).uniform(size=(2, 16, 24, 3)).astype(np.float32)
    variables = _perturbed(net, x, lambda rng, shape: 0.2 * rng.uniform(size=shape))
    fn = lambda img: jnp.transpose(net.apply(variables, jnp.transpose(img, (0, 2, 3, 1))), (0, 3, 1, 2))
    image = x.transpose(0, 3, 1, 2)
    raw = _with_layout_noise(bx_onnx.trace_onnx(fn, image.shape, optimize=False))
    opt = graph_opt.optimize(raw)
    onnx.checker.check_model(opt, full_check=True)
    ref = np.asarray(fn(image))
    # ELU outputs cross zero, so the error is relative to the largest value.
    assert np.abs(bx_onnx.run_onnx(opt, image) - ref).max() < 1e-5 * np.abs(ref).max()
    before, after = graph_opt.op_counts(raw), graph_opt.op_counts(opt)
    assert before.get("BatchNormalization", 0) == 2 and "BatchNormalization" not in after
    assert after.get("HardSwish") == 2 and "Clip" not in after
    # A Transpose pair around each Conv; after the clean-up none is left between them.
    assert before.get("Transpose", 0) >= 4 and after.get("Transpose", 0) == 0


def test_tensorrt_check_flags_unsupported_ops_and_opsets():
    from onnx import helper, TensorProto

    node = helper.make_node("NonZeroXYZ", ["a"], ["b"])
    g = helper.make_graph([node], "g", [helper.make_tensor_value_info("a", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("b", TensorProto.FLOAT, [1])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    problems = bx_onnx.check_tensorrt_compat(m)
    assert any("NonZeroXYZ" in p for p in problems) and any("opset is 18" in p for p in problems)
    ops = bx_onnx.tensorrt_ops()
    assert {"Conv", "Gemm", "Softmax", "Erf", "HardSwish", "Elu", "LayerNormalization"} <= ops
    assert "Gelu" not in ops  # an opset-20 op: TensorRT 8.6 cannot parse it


class _Patterns(nn.Module):
    """The decoder's upsample + reflect pad and an attention-like token block, in small."""

    @nn.compact
    def __call__(self, x):
        from borejax.models import layers

        # As in the decoder, the upsampled tensor is computed (conv + ELU), not the graph input.
        y = layers.upsample2x_bilinear(jax.nn.elu(nn.Conv(4, (1, 1), name="upconv")(x)))
        y = nn.Conv(8, (3, 3), padding="VALID", name="conv")(layers.reflect_pad(y))
        b, h, w, c = y.shape
        t = nn.LayerNorm(epsilon=1e-6, use_fast_variance=False, name="ln")(y)
        # Tokens on one axis (jax2onnx lowers a one-axis softmax only), as MPViT's FactorAtt.
        qkv = nn.Dense(3 * c, name="qkv")(t).reshape(b, h * w, 3 * c)
        q, k, v = (a.reshape(b, h * w, 2, c // 2) for a in jnp.split(qkv, 3, axis=-1))
        k = jax.nn.softmax(k, axis=1)  # over all tokens, as MPViT's factorised attention
        kv = jnp.einsum("bnhk,bnhv->bhkv", k, v)
        att = jnp.einsum("bnhk,bhkv->bnhv", q, kv).reshape(b, h, w, c)
        return layers.gelu(nn.Dense(c, name="proj")(att)) + y


def test_upsample_pad_layernorm_gelu_softmax_rewrites_are_exact():
    net = _Patterns()
    x = np.random.default_rng(2).standard_normal((1, 6, 8, 4)).astype(np.float32)
    variables = _perturbed(net, x, lambda rng, shape: 0.3 * rng.standard_normal(shape))
    fn = lambda img: jnp.transpose(net.apply(variables, jnp.transpose(img, (0, 2, 3, 1))), (0, 3, 1, 2))
    image = x.transpose(0, 3, 1, 2)
    raw = bx_onnx.trace_onnx(fn, image.shape, optimize=False)
    opt = graph_opt.optimize(raw)
    onnx.checker.check_model(opt, full_check=True)
    ref = np.asarray(fn(image))
    assert np.abs(bx_onnx.run_onnx(opt, image) - ref).max() < 1e-5 * np.abs(ref).max()
    ops = graph_opt.op_counts(opt)
    assert ops.get("Resize") == 1 and ops.get("Pad") == 1 and ops.get("LayerNormalization") == 1
    assert "Einsum" not in ops and ops.get("MatMul") == 2
    resize = next(n for n in opt.graph.node if n.op_type == "Resize")
    scales = next(t for t in opt.graph.initializer if t.name == resize.input[2])
    assert onnx.numpy_helper.to_array(scales).tolist() == [1, 1, 2, 2]  # NCHW after Transpose sinking
    softmax = next(n for n in opt.graph.node if n.op_type == "Softmax")
    assert softmax.attribute[0].i == 3  # the token axis, moved last
    assert bx_onnx.check_tensorrt_compat(opt) == []
    # With a symbolic batch the same rewrites apply once the run-time shape arithmetic is resolved
    # (reshape targets get -1 for the batch), and the batch stays free.
    dyn = graph_opt.optimize(bx_onnx.trace_onnx(fn, image.shape, dynamic_batch=True, optimize=False))
    dyn_ops = graph_opt.op_counts(dyn)
    assert "Shape" not in dyn_ops and "Range" not in dyn_ops, dyn_ops
    assert all(dyn_ops.get(k) == ops[k] for k in ("Resize", "Pad", "LayerNormalization", "MatMul", "Softmax"))
    assert any(-1 in onnx.numpy_helper.to_array(t).tolist() for t in dyn.graph.initializer
               if t.data_type == onnx.TensorProto.INT64 and len(t.dims) == 1)
    images = np.random.default_rng(4).standard_normal((3, *image.shape[1:])).astype(np.float32)
    got = bx_onnx.run_onnx(dyn, images)
    ref3 = np.asarray(fn(images))
    assert np.abs(got - ref3).max() < 1e-5 * np.abs(ref3).max()


def test_fp16_copy_clamps_weights_to_the_float16_range():
    """A weight beyond float16's range becomes ±65504, not inf (a plain astype gives inf), a tiny
    nonzero one the smallest subnormal, not 0; the copy keeps float32 I/O, sorted, and runs."""
    from onnx import helper, numpy_helper

    w = np.array([[1e5, -2e5], [0.5, 1e-9]], np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["image", "w"], ["mm"]), helper.make_node("Relu", ["mm"], ["depth"])], "g",
        [helper.make_tensor_value_info("image", onnx.TensorProto.FLOAT, [1, 2])],
        [helper.make_tensor_value_info("depth", onnx.TensorProto.FLOAT, [1, 2])],
        [numpy_helper.from_array(w, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    with np.errstate(over="ignore"):
        assert np.isinf(w.astype(np.float16)).any()  # what an unclamped cast would store
    m16 = bx_onnx.to_float16(model)
    onnx.checker.check_model(m16, full_check=True)  # also: nodes in topological order
    (w16,) = [numpy_helper.to_array(t) for t in m16.graph.initializer]
    assert w16.dtype == np.float16
    np.testing.assert_array_equal(w16, np.array([[65504, -65504], [0.5, 5.96e-8]], np.float16))
    out = bx_onnx.run_onnx(m16, np.array([[1.0, 0.0]], np.float32))
    assert out.dtype == np.float32 and np.isfinite(out).all() and out[0, 0] == 65504
