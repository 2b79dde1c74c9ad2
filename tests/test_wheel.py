"""The installed package, as a user gets it: the wheel holds every file the code reads, installs
(not editable) into a fresh venv with the lock as constraints, and its console scripts train,
infer and export from a folder that is not the checkout."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from tests.marks import slow

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = ("borejax-train", "borejax-infer", "borejax-evaluate", "borejax-export", "borejax-convert",
           "borejax-video-to-dataset", "borejax-pseudo-depth")

# One worker for the module: its wheel fixture is built once, and two in-tree `pip wheel` builds at
# once collide in build/ (seen: "File exists: build/bdist.../borejax-0.1.0.dist-info").
pytestmark = slow("wheel")


def _run(cmd, cwd, env, timeout=600) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{cmd}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> pathlib.Path:
    dist = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", dist, REPO], cwd=dist, env=os.environ)
    (path,) = dist.glob("borejax-*.whl")
    return path


def test_the_wheel_holds_every_file_the_code_reads(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    # Every module of the package and every shipped config, under borejax/ ...
    want = {f"borejax/{p.relative_to(REPO / 'borejax')}" for p in (REPO / "borejax").rglob("*.py")}
    want |= {f"borejax/configs/{p.name}" for p in (REPO / "configs").glob("*.py")}
    want |= {"borejax/export/tensorrt_ops.txt"}  # the data files
    # ... and the board package's modules, which borejax imports, under borejax_deploy/ ...
    deploy = REPO / "deploy" / "borejax_deploy"
    want |= {f"borejax_deploy/{p.relative_to(deploy)}" for p in deploy.rglob("*.py")}
    assert want - names == set()
    # ... and nothing else: the packages and their metadata, none of the checkout's tests (the PyTorch
    # reference, tests/reference, among them) or bench tools, at the top or inside the package.
    assert {n.split("/")[0] for n in names} == {"borejax", "borejax_deploy",
                                                "-".join(wheel.name.split("-")[:2]) + ".dist-info"}
    assert {n for n in names if n.startswith("borejax_deploy/")} == {n for n in want if n.startswith("borejax_deploy/")}
    assert not [n for n in names if {"tests", "benchlib", "reference"} & set(n.split("/"))]
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert all(f"{s} = borejax.cli:" in text for s in SCRIPTS), text


def test_installed_commands_run_from_any_folder(wheel, tmp_path):
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", venv], cwd=tmp_path, env=os.environ)
    bin_ = venv / "bin"
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PYTHONPATH", "VIRTUAL_ENV")}
    _run([bin_ / "pip", "install", "-q", "-c", REPO / "requirements-lock.txt", f"{wheel}[export]"], cwd=tmp_path,
         env=env, timeout=900)
    work = tmp_path / "elsewhere"
    work.mkdir()
    # The suite's compilation cache and datasets (tests/conftest.py): the smoke run's programs.
    env.update(BOREJAX_JEMALLOC="0")
    py = bin_ / "python"

    # The package, not the checkout: and importing it leaves XLA_FLAGS as it was.
    probe = ("import os, borejax; f = os.environ.get('XLA_FLAGS'); import borejax.models, borejax.train; "
             "assert os.environ.get('XLA_FLAGS') == f; import borejax_deploy; "
             "print(borejax.__file__); print(borejax_deploy.__file__)")
    printed = _run([py, "-c", probe], cwd=work, env=env).stdout.splitlines()
    assert len(printed) == 2 and all(str(venv) in line for line in printed), printed
    # Every shipped config by name, and a user's own file by path.
    names = ("default", "smoke", "nyu", "kitti", "teacher", "stage1", "stage2")
    _run([py, "-c", f"from borejax import train; [train.load_config_file(n) for n in {names!r}]"], cwd=work, env=env)
    mine = work / "mine.py"
    mine.write_text("from borejax.config import base_config\n\ndef get_config():\n"
                    "    c = base_config()\n    c.batch_size = 3\n    return c\n")
    assert "batch_size = 3" in _run([bin_ / "borejax-train", "--config", mine, "--help"], cwd=work, env=env).stdout
    for script in SCRIPTS[1:]:
        assert "usage" in _run([bin_ / script, "--help"], cwd=work, env=env).stdout.lower(), script

    # Train (the smoke config's stage 1, one step) to a checkpoint; infer on an image; export.
    train = _run([bin_ / "borejax-train", "--config", "smoke", "--workdir", "run", "--config.stage=stage1",
                  "--config.stage1.epochs=1", "--config.stage1.steps_per_epoch=1"], cwd=work, env=env)
    assert "XLA_FLAGS +=" in train.stderr  # the CLI's CPU defaults, announced
    assert (work / "run" / "export" / "depthnet").is_dir()
    import cv2

    cv2.imwrite(str(work / "photo.png"), np.random.default_rng(0).integers(0, 255, (70, 90, 3), np.uint8))
    _run([bin_ / "borejax-infer", "--checkpoint", "run", "--input", "photo.png", "--output", "out", "--no-progress"],
         cwd=work, env=env)
    assert np.load(work / "out" / "photo_depth.npy").shape == (70, 90)
    _run([bin_ / "borejax-export", "--checkpoint", "run", "--height", 64, "--width", 96, "--output", "depth.onnx"],
         cwd=work, env=env)
    check = ("import numpy as np, onnxruntime as ort; s = ort.InferenceSession('depth.onnx'); "
             "i = s.get_inputs()[0]; x = np.random.rand(1, 3, *i.shape[2:]).astype(np.float32); "
             "d = s.run(None, {i.name: x})[0]; assert d.shape == (1, 1, *i.shape[2:]) and np.isfinite(d).all(), d.shape")
    _run([py, "-c", check], cwd=work, env=env)
