"""borejax.evaluate: metrics + DBE on a small SC-Depth test folder, JSON output, protocol switches,
bad input. Uses the same random checkpoint recipe and network size as test_infer (one compile)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from borejax import evaluate, metrics
from borejax.data import pipeline
from borejax.models import DepthNet
from borejax.infer import depth_forward
from tests.test_infer import BATCH, ENCODER, H, W, _rgb, random_depthnet_variables


@pytest.fixture(scope="module")
def data(tmp_path_factory, micro_checkpoint):
    """testing/color + testing/depth (NYU png convention, /5000), 3 images of 60x90 (3 = 2 + 1)."""
    root = tmp_path_factory.mktemp("evalset")
    (root / "testing" / "color").mkdir(parents=True)
    (root / "testing" / "depth").mkdir(parents=True)
    y, x = np.mgrid[0:60, 0:90]
    for k in range(3):
        cv2.imwrite(str(root / "testing" / "color" / f"{k:03d}.jpg"), _rgb(60, 90, k)[:, :, ::-1])
        depth = 1.0 + 3.0 * (x > 30 + 10 * k) + 0.01 * y  # a step: boundaries for DBE
        depth[:3, :3] = 0  # invalid pixels
        cv2.imwrite(str(root / "testing" / "depth" / f"{k:03d}.png"), np.round(depth * 5000).astype(np.uint16))
    return root, micro_checkpoint


def _batches(root):
    return pipeline.eval_batches(root, "test", height=H, width=W, batch_size=BATCH, depth_scale=5000.0)


def test_library_matches_metrics_module(data):
    root, _ = data
    variables = random_depthnet_variables(seed=0)
    model = DepthNet(encoder=ENCODER)
    res = evaluate.evaluate_depth(variables, model, _batches(root), "folder", max_depth=10.0)
    assert res["num_images"] == 3 and res["edge_source"] == "Canny on GT depth"
    # Independent recomputation: forward each batch, per-image errors, mean over images.
    rows, accs = [], []
    for batch in _batches(root):
        img = batch["img"]
        n = img.shape[0]
        img = np.concatenate([img, np.zeros((BATCH - n,) + img.shape[1:], np.float32)])
        pred = np.asarray(depth_forward()(model, variables, img))[:n]
        rows.append(metrics.depth_errors_per_image(batch["depth"], pred, "folder", max_depth=10.0))
        full = metrics.resize_bilinear(pred[..., 0], 60, 90)
        accs += [metrics.depth_boundary_error(metrics.edges_from_depth(batch["depth"][j]), full[j])[0] for j in range(n)]
    rows = np.concatenate(rows)
    for i, name in enumerate(metrics.METRIC_NAMES):
        assert res[name] == pytest.approx(float(rows[:, i].mean()), rel=1e-6)
    assert res["dbe_acc"] == pytest.approx(np.mean(accs))
    assert 0 < res["abs_rel"] < 5 and 0 <= res["a1"] <= 1 and np.isfinite(res["dbe_comp"])
    # Protocol switches change the numbers (raw predictions are far from the GT scale).
    raw = evaluate.evaluate_depth(variables, model, _batches(root), "folder", median_scaling=False,
                                  max_depth=10.0, dbe=False)
    assert raw["abs_rel"] != pytest.approx(res["abs_rel"]) and np.isnan(raw["dbe_acc"])
    with pytest.raises(ValueError, match="only with median scaling"):
        evaluate.evaluate_depth(variables, model, _batches(root), "folder", median_scaling=False, baseline=True)


def test_baseline_is_the_gt_median_everywhere(data):
    root, _ = data
    variables = random_depthnet_variables(seed=0)
    model = DepthNet(encoder=ENCODER)
    res = evaluate.evaluate_depth(variables, model, _batches(root), "folder", max_depth=10.0, dbe=False,
                                  baseline=True)
    const = res["constant"]
    assert set(const) == set(metrics.METRIC_NAMES)
    # By hand: each image's valid GT, its lower median as the prediction, relative error, mean.
    rels, a1s = [], []
    for batch in _batches(root):
        for g in batch["depth"]:
            g = g[(g > 0.1) & (g < 10.0)].astype(np.float64)
            med = np.sort(g)[(g.size - 1) // 2]
            rels.append(np.mean(np.abs(g - med) / g))
            a1s.append(np.mean(np.maximum(g / med, med / g) < 1.25))
    assert len(rels) == 3
    assert const["abs_rel"] == pytest.approx(np.mean(rels), rel=1e-5)
    assert const["a1"] == pytest.approx(np.mean(a1s), rel=1e-6)
    # the network's own numbers are the ones without the baseline
    plain = evaluate.evaluate_depth(variables, model, _batches(root), "folder", max_depth=10.0, dbe=False)
    assert all(res[k] == plain[k] for k in metrics.METRIC_NAMES)


def test_cli_table_and_json(data, tmp_path, capsys):
    root, ckpt = data
    out = tmp_path / "res.json"
    rc = evaluate.main(["--checkpoint", str(ckpt), "--dataset", "nyu", "--data-dir", str(root), "--height", str(H),
                        "--width", str(W), "--batch-size", str(BATCH), "--json", str(out), "--no-crop",
                        "--no-progress", "--baseline"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "abs_rel" in text and "dbe_acc" in text and "Canny on GT depth" in text
    assert "network" in text and "constant prediction" in text
    record = json.loads(out.read_text())
    assert set(record["constant_prediction"]) == set(metrics.METRIC_NAMES)
    assert record["constant_prediction"]["abs_rel"] != pytest.approx(record["metrics"]["abs_rel"])
    assert record["num_images"] == 3 and record["protocol"]["max_depth"] == 10.0
    assert record["protocol"]["crop"] is False and record["protocol"]["median_scaling"] is True
    assert set(metrics.METRIC_NAMES) <= set(record["metrics"]) and "dbe_comp" in record["metrics"]
    # Default protocol: the NYU crop (rows 45:471, columns 41:601) keeps only part of this small GT.
    out2 = tmp_path / "crop.json"
    assert evaluate.main(["--checkpoint", str(ckpt), "--dataset", "nyu", "--data-dir", str(root), "--height", str(H),
                          "--width", str(W), "--batch-size", str(BATCH), "--json", str(out2), "--no-progress",
                          "--no-dbe"]) == 0
    cropped = json.loads(out2.read_text())
    assert cropped["protocol"]["crop"] is True and cropped["metrics"]["dbe_acc"] is None
    assert cropped["metrics"]["abs_rel"] != pytest.approx(record["metrics"]["abs_rel"])
    assert "constant_prediction" not in cropped


def test_bad_inputs(data, tmp_path, capsys):
    root, ckpt = data
    base = ["--dataset", "folder", "--height", str(H), "--width", str(W), "--no-progress"]
    assert evaluate.main(["--checkpoint", str(tmp_path / "missing"), "--data-dir", str(root)] + base) != 0
    assert "missing" in capsys.readouterr().err
    assert evaluate.main(["--checkpoint", str(ckpt), "--data-dir", str(tmp_path / "nodata")] + base) != 0
    assert "nodata" in capsys.readouterr().err
    assert evaluate.main(["--checkpoint", str(ckpt), "--data-dir", str(root), "--dataset", "folder",
                          "--height", "70", "--width", str(W)]) != 0
    assert "--height 70" in capsys.readouterr().err
    assert evaluate.main(["--checkpoint", str(ckpt), "--data-dir", str(root), "--json",
                          str(tmp_path / "no" / "r.json")] + base) != 0
    assert "r.json" in capsys.readouterr().err
    assert evaluate.main(["--checkpoint", str(ckpt), "--data-dir", str(root), "--baseline",
                          "--no-median-scaling"] + base) == 2
    assert "--baseline needs median scaling" in capsys.readouterr().err


def test_default_size_is_the_checkpoints_training_size(data, tmp_path, capsys):
    """No --height/--width: a checkpoint that records its training size is evaluated at it."""
    from borejax import checkpoint

    root, _ = data
    ckpt = tmp_path / "trained"
    checkpoint.save_variables(ckpt, random_depthnet_variables(seed=0),
                              {"model": "depthnet", "encoder": ENCODER, "height": H, "width": W})
    assert evaluate.main(["--checkpoint", str(ckpt), "--dataset", "folder", "--data-dir", str(root),
                          "--batch-size", str(BATCH), "--no-progress", "--no-dbe"]) == 0
    assert f"3 images at {H}x{W}," in capsys.readouterr().out
