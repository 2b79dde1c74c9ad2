"""borejax.checkpoint: save / load of inference variables with metadata."""

import json

import numpy as np
import pytest

from borejax import checkpoint


def variables():
    rng = np.random.default_rng(0)
    return {
        "params": {"encoder": {"conv": {"kernel": rng.normal(size=(3, 3, 2, 4)).astype(np.float32),
                                        "bias": np.zeros(4, np.float32)}}},
        "batch_stats": {"encoder": {"bn": {"mean": rng.normal(size=4).astype(np.float32),
                                           "var": np.ones(4, np.float32)}}},
    }


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], dict):
            assert_same(a[k], b[k])
        else:
            np.testing.assert_array_equal(a[k], b[k])
            assert a[k].dtype == b[k].dtype


def test_round_trip_with_metadata(tmp_path):
    meta = {"model": "depthnet", "encoder": "mpvit_tiny", "epoch": 3}
    path = checkpoint.save_variables(tmp_path / "ck", variables(), meta)
    loaded, loaded_meta = checkpoint.load_variables(path)
    assert_same(loaded, variables())
    assert loaded_meta == meta
    assert json.loads((path / checkpoint.METADATA_FILE).read_text()) == meta
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]  # no temporary left behind


def test_overwrites_a_checkpoint_but_nothing_else(tmp_path):
    checkpoint.save_variables(tmp_path / "ck", variables(), {"model": "depthnet"})
    changed = variables()
    changed["params"]["encoder"]["conv"]["bias"] += 1
    checkpoint.save_variables(tmp_path / "ck", changed, {"model": "depthnet", "v": 2})
    loaded, meta = checkpoint.load_variables(tmp_path / "ck")
    assert meta["v"] == 2 and np.all(loaded["params"]["encoder"]["conv"]["bias"] == 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]
    (tmp_path / "data").mkdir()
    with pytest.raises(FileExistsError, match="not a borejax checkpoint"):
        checkpoint.save_variables(tmp_path / "data", variables(), {"model": "depthnet"})


def test_metadata_must_name_the_model(tmp_path):
    with pytest.raises(ValueError, match="'model'"):
        checkpoint.save_variables(tmp_path / "ck", variables(), {"encoder": "mpvit_tiny"})
    assert not (tmp_path / "ck").exists()


def test_training_workdir_uses_export_depthnet(tmp_path):
    checkpoint.save_variables(tmp_path / "workdir" / "export" / "depthnet", variables(), {"model": "depthnet"})
    loaded, meta = checkpoint.load_variables(tmp_path / "workdir")
    assert meta["model"] == "depthnet"
    assert_same(loaded, variables())


def test_errors_name_the_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        checkpoint.load_variables(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty.*borejax\.json"):
        checkpoint.load_variables(tmp_path / "empty")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / checkpoint.METADATA_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="broken"):
        checkpoint.load_variables(tmp_path / "broken")
