"""tools/benchlib/pose.py: the pose errors that `bench.py pose` reports."""

import argparse
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tools"))
from benchlib import pose  # noqa: E402


def test_pose_errors_scale_direction_and_rotation():
    true = np.array([[0.06, 0.0, 0.02, 0.0, 0.02, 0.0],
                     [0.0, 0.05, 0.0, 0.01, 0.0, 0.0],
                     [0.03, 0.0, 0.04, 0.0, 0.0, 0.0]])
    # The network's translation is in its own depth units: half the metres with depth twice too small.
    pred = true.copy()
    pred[:, :3] *= 0.5
    pred[1, :3] *= -1.0  # backwards
    pred[2, 3:] = [0.0, 0.01, 0.0]  # a rotation where there is none
    pred[0, 3:] = 0.0  # no rotation where there is one
    err = pose.pose_errors(true, pred, np.array([2.0, 2.0, 2.0]))
    np.testing.assert_allclose(err["t_true"], np.linalg.norm(true[:, :3], axis=1))
    np.testing.assert_allclose(err["t_ratio"], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(err["cos"], [1.0, -1.0, 1.0])
    np.testing.assert_allclose(err["rot_true_deg"], np.degrees([0.02, 0.01, 0.0]))
    # no rotation predicted: the error is the true rotation's size
    np.testing.assert_allclose(err["rot_error_deg"], np.degrees([0.02, 0.0, 0.01]))
    # a wrong depth ratio shows in the length, not the direction
    err = pose.pose_errors(true, pred, np.array([4.0, 4.0, 4.0]))
    np.testing.assert_allclose(err["t_ratio"], [2.0, 2.0, 2.0])
    np.testing.assert_allclose(err["cos"], [1.0, -1.0, 1.0])


def test_checkpoint_is_required_and_named(tmp_path):
    args = argparse.Namespace(checkpoint=None, data=None, split="val", quick=True)
    with pytest.raises(SystemExit, match="--checkpoint"):
        pose.run(args)
    args.checkpoint = str(tmp_path)
    with pytest.raises(SystemExit, match=str(tmp_path)):
        pose.run(args)


def test_chunks_cover_every_row_once_with_one_shape():
    shapes = set()

    def fn(a, b):
        shapes.add(a.shape)
        return a + 10 * b

    a, b = np.arange(19.0)[:, None], np.ones((19, 1))
    out = pose._in_chunks(fn, a, b, size=8)
    np.testing.assert_array_equal(out, a + 10)
    assert shapes == {(8, 1)}
