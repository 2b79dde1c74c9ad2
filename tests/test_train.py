"""Training: the real entry point end to end (smoke config), resume after kill -9, one compile,
non-finite stop, data parallel over 4 CPU devices and over two processes."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from tests.marks import slow
from tests.train_step_case import build_case

REPO = pathlib.Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "configs" / "smoke.py")


# The tests sharing the smoke run (or the 4-device run) form a group each, so that the two run
# beside each other on two workers; they are whole training runs, in the slow tier.
SMOKE_GROUP = slow("train_smoke")
DEVICES_GROUP = slow("train_devices")


def _env() -> dict:
    """A subprocess's environment: the suite's compilation cache and datasets (conftest.py)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("XLA_FLAGS", None)
    return env


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    return {"base": tmp_path_factory.mktemp("train")}


@pytest.fixture(scope="module")
def smoke_run(shared):
    """The real CLI, in-process, on configs/smoke.py: all three stages."""
    from borejax import train

    workdir = shared["base"] / "smoke"
    t0 = time.time()
    rc = train.main(["--config", SMOKE, "--workdir", str(workdir)])
    return {"rc": rc, "workdir": workdir, "seconds": time.time() - t0}


def _assert_same_tree(got, want) -> None:
    """The same tree structure and exactly the same arrays."""
    import jax

    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _final_params(workdir: pathlib.Path) -> list[np.ndarray]:
    from borejax import checkpoint

    import jax
    v, _ = checkpoint.load_variables(workdir / "export" / "depthnet")
    p, _ = checkpoint.load_variables(workdir / "export" / "posenet")
    return [np.asarray(x) for x in jax.tree_util.tree_leaves((v, p))]


@SMOKE_GROUP
def test_smoke_trains_all_stages_and_writes_outputs(smoke_run):
    assert smoke_run["rc"] == 0
    wd = smoke_run["workdir"]
    for stage in ("teacher", "stage1", "stage2"):
        done = json.loads((wd / stage / "done.json").read_text())
        assert done["steps"] > 0
        # One compile of the train step for the whole stage.
        assert done["compiles"] == 1, done
    s1 = json.loads((wd / "stage1" / "done.json").read_text())
    assert np.isfinite(s1["best_metric"]) and 0 < s1["best_metric"] < 10
    assert {"abs_rel", "a1", "dbe_acc", "dbe_comp"} <= set(s1["best_val"])
    # The two references: the untrained network, and a constant prediction (no DBE: no edges).
    assert {"abs_rel", "dbe_acc"} <= set(s1["untrained_val"])
    assert "abs_rel" in s1["constant_val"] and "dbe_acc" not in s1["constant_val"]
    assert s1["constant_val"]["abs_rel"] != s1["untrained_val"]["abs_rel"]
    records = [json.loads(x) for x in (wd / "metrics.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in records} == {"teacher", "stage1", "stage2"}
    assert any(r["kind"] == "val" and "abs_rel" in r for r in records)
    assert [r["abs_rel"] for r in records if r["kind"] == "val_constant"] == [s1["constant_val"]["abs_rel"]]
    assert all(np.isfinite(r["loss"]) for r in records if r["kind"] == "train")
    stage2 = [r for r in records if r["stage"] == "stage2" and r["kind"] == "train"]
    assert stage2 and all(r["semantic"] > 0 for r in stage2)  # L_sem is active in stage 2 only
    stage1 = [r for r in records if r["stage"] == "stage1" and r["kind"] == "train"]
    assert all(r["semantic"] == 0 for r in stage1)
    assert list((wd / "tb").glob("events.out.tfevents.*"))
    assert (wd / "curves.png").stat().st_size > 1000
    assert (wd / "export" / "depthnet").is_dir() and (wd / "export" / "posenet").is_dir()


@SMOKE_GROUP
def test_finished_run_started_again_exits_without_training(smoke_run, capsys):
    from borejax import train

    before = _final_params(smoke_run["workdir"])
    t0 = time.time()
    rc = train.main(["--config", SMOKE, "--workdir", str(smoke_run["workdir"])])
    elapsed = time.time() - t0
    out = capsys.readouterr().out
    assert rc == 0
    assert out.count("already finished") == 3
    assert "stage1: best validation AbsRel" in out and "; untrained " in out
    assert f"export: {smoke_run['workdir'].resolve() / 'export'} holds stage2/best" in out
    assert elapsed < max(20.0, 0.25 * smoke_run["seconds"])
    for a, b in zip(before, _final_params(smoke_run["workdir"])):
        np.testing.assert_array_equal(a, b)


def test_summary_says_when_stage1_beat_stage2(tmp_path):
    from borejax.train import summary_lines

    results = {"teacher": {"steps": 60, "best_metric": None},
               "stage1": {"steps": 170, "best_metric": 0.2230, "best_epoch": 3, "untrained_val": {"abs_rel": 0.2414},
                          "constant_val": {"abs_rel": 0.2276}},
               "stage2": {"steps": 50, "best_metric": 0.2278, "best_epoch": 1}}
    lines = summary_lines(results, tmp_path)
    assert lines[:3] == ["teacher: 60 steps (segmentation; no depth validation)",
                         "stage1: best validation AbsRel 0.2230 (epoch 3); untrained 0.2414; constant prediction 0.2276",
                         "stage2: best validation AbsRel 0.2278 (epoch 1)"]
    assert lines[3] == f"export: {tmp_path / 'export'} holds stage2/best"
    assert lines[4].startswith("note: stage 1's best (0.2230) beat stage 2's (0.2278)")
    assert str(tmp_path / "stage1" / "best") in lines[4]
    results["stage2"]["best_metric"] = 0.2200
    assert not any(x.startswith("note:") for x in summary_lines(results, tmp_path))
    only1 = summary_lines({"stage1": results["stage1"]}, tmp_path)
    assert only1[-1] == f"export: {tmp_path / 'export'} holds stage1/best"


def test_help_lists_the_given_configs_fields(capsys):
    from borejax import train

    assert train.main(["--config", SMOKE, "--help"]) == 0
    out = capsys.readouterr().out
    # The docstring's continued command line is printed as two lines, not joined.
    assert "--workdir runs/nyu \\\n        --config.data.root=" in out
    assert f"Config fields of {SMOKE}" in out
    smoke = train.load_config_file(SMOKE)
    fields = dict(train.config_fields(smoke))
    assert len(fields) > 30 and fields["data.height"] != train.load_config_file(str(train.DEFAULT_CONFIG)).data.height
    for name in ("stage1.lr", "data.height", "loss.semantic", "data.synthetic.scenes"):
        assert f"  {name} = {fields[name]!r}\n" in out
    assert out.count("--workdir") >= 3 and out.count("  --workdir DIR") == 1


@pytest.mark.parametrize("args, message", [
    (["--config.stage1.lrr=1"], "default.py has no field 'stage1.lrr'; did you mean stage1.lr"),
    (["--config", SMOKE, "--config.stag", "stage1"], "smoke.py has no field 'stag'; did you mean stage"),
    (["--config", "configs/nope.py"], "--config configs/nope.py: no such file, and not one of borejax's configs"),
    (["--config", "nope"], "--config nope: no such file, and not one of borejax's configs (default, kitti, nyu, smoke"),
    (["--config=configs/nope.py", "--help"], "--config configs/nope.py: no such file"),
    (["--config.stage1.lr=abc"], "flag --config.stage1.lr=abc: could not convert string to float"),
    (["--workdirr", "x"], "Unknown command line flag 'workdirr'"),
])
def test_bad_flags_and_config_files_are_named(args, message, capsys, tmp_path):
    from borejax import train

    assert train.main(args + ["--workdir", str(tmp_path / "wd")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err
    assert not (tmp_path / "wd").exists()


def test_main_in_a_starting_worker_process_stops_at_once(monkeypatch, tmp_path):
    """A script that trains at its top level: each spawned data-loader worker imports it again and
    calls main while it is still starting. main stops there, before any work, and says why (the
    parent then reports the dead worker; the renderer's case is test_data_synthetic's)."""
    import multiprocessing

    from borejax import train
    from borejax.data import DataError

    monkeypatch.setattr(multiprocessing.current_process(), "_inheriting", True, raising=False)
    with pytest.raises(DataError, match=r'borejax\.train\.main .*if __name__ == "__main__":'):
        train.main(["--config", SMOKE, "--workdir", str(tmp_path / "w")])
    assert not (tmp_path / "w").exists()


def test_broken_config_file_is_named(tmp_path, capsys):
    from borejax import train

    bad = tmp_path / "bad.py"
    bad.write_text("def get_config():\n    return undefined_name\n")
    assert train.main(["--config", str(bad)]) == 2
    assert f"error: --config {bad}: cannot load it (NameError: " in capsys.readouterr().err


def test_curves_use_one_colour_per_stage_in_both_panels():
    from borejax.train import STAGE_COLORS, curves_figure

    records = [{"stage": "teacher", "kind": "train", "step": s, "loss": 2.0 - 0.1 * s} for s in range(3)]
    for stage in ("stage1", "stage2"):
        records += [{"stage": stage, "kind": "train", "step": s, "loss": 0.3 - 0.01 * s} for s in range(4)]
        records += [{"stage": stage, "kind": "val", "step": 3, "abs_rel": 0.23}]
    records.append({"stage": "stage1", "kind": "val_untrained", "step": 0, "abs_rel": 0.24})
    records.append({"stage": "stage1", "kind": "val_constant", "step": 0, "abs_rel": 0.228})
    fig = curves_figure(records)
    import matplotlib.colors as mcolors

    colours = [{line.get_label(): mcolors.to_hex(line.get_color()) for line in ax.lines} for ax in fig.axes]
    assert set(colours[0]) == {"teacher", "stage1", "stage2"} and set(colours[1]) == {"stage1", "stage2", "untrained", "constant prediction"}
    for stage in ("stage1", "stage2"):
        assert colours[0][stage] == colours[1][stage] == mcolors.to_hex(STAGE_COLORS[stage])
    assert colours[1]["stage2"] != colours[1]["stage1"]
    # stage 2 is drawn after stage 1's last step
    assert min(fig.axes[0].lines[2].get_xdata()) == 4


@SMOKE_GROUP
def test_kill9_then_resume_matches_uninterrupted(smoke_run, shared, tmp_path):
    """Kill the real CLI with SIGKILL once stage 1 has checkpointed, resume, compare to the
    uninterrupted in-process run."""
    workdir = tmp_path / "killed"
    cmd = [sys.executable, "-m", "borejax.train", "--config", SMOKE, "--workdir", str(workdir)]
    env = _env()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = workdir / "stage1" / "checkpoints"
    deadline = time.time() + 300
    try:
        while time.time() < deadline and proc.poll() is None:
            if ckpt.is_dir() and any(p.name.isdigit() for p in ckpt.iterdir()):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed: " + proc.stderr.read().decode()[-2000:]
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert not (workdir / "stage1" / "done.json").exists()
    res = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resumed from step" in res.stdout
    # Synchronous saves: orbax's "waiting for previous save" warning would break the bar.
    assert "Waiting for previous save" not in res.stderr
    for a, b in zip(_final_params(smoke_run["workdir"]), _final_params(workdir)):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-6)


def test_learning_rate_is_state_not_a_compiled_constant(tmp_path):
    """Runs that differ only in their learning rate lower to the same program (one persistent-cache
    entry), the rate still takes effect, and a restored state takes the rate it is given."""
    import jax
    import jax.numpy as jnp
    import orbax.checkpoint as ocp

    from borejax import steps, train
    from borejax.configs import smoke

    cfg = smoke.get_config()  # its optimizer fields (Adam's betas)
    params = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.ones(3)}
    grads = jax.tree_util.tree_map(lambda x: 0.5 * x + 1.0, params)
    fresh = {lr: steps.TrainState.create(params, {}, train.make_optimizer(lr, cfg)) for lr in (1e-4, 1e30)}
    update = jax.jit(lambda s, g: s.apply_gradients(g, {}))
    texts = {lr: update.lower(s, grads).as_text() for lr, s in fresh.items()}
    assert texts[1e-4] == texts[1e30]
    small, huge = (update(fresh[lr], grads).params["w"] for lr in (1e-4, 1e30))
    assert float(jnp.max(jnp.abs(small - params["w"]))) < 1e-3 < float(jnp.min(jnp.abs(huge - params["w"])))

    mngr = ocp.CheckpointManager(tmp_path / "ckpt", options=ocp.CheckpointManagerOptions(create=True))
    mngr.save(0, args=ocp.args.StandardSave(fresh[1e30]))
    mngr.wait_until_finished()
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, fresh[1e-4])
    restored = mngr.restore(0, args=ocp.args.StandardRestore(abstract))
    assert restored.opt_state.hyperparams["learning_rate"] == np.float32(1e30)
    resumed = fresh[1e-4].replace(opt_state=train.with_learning_rate(restored.opt_state, 1e-4))
    np.testing.assert_array_equal(update(resumed, grads).params["w"], small)


@SMOKE_GROUP
def test_non_finite_loss_stops_and_keeps_last_checkpoint(shared, tmp_path, capsys):
    from borejax import train

    workdir = tmp_path / "nan"
    # A huge learning rate blows the weights up within a couple of Adam steps. The learning rate
    # is optimizer state, so this reuses the smoke run's stage-1 compile from the shared cache.
    rc = train.main(["--config", SMOKE, "--workdir", str(workdir), "--config.stage=stage1",
                     "--config.stage1.lr=1e30", "--config.stage1.epochs=4"])
    err = capsys.readouterr().err
    assert rc != 0
    assert "non-finite" in err and "stage1" in err
    assert not (workdir / "stage1" / "done.json").exists()


def _video_like_dataset(root: pathlib.Path, out: pathlib.Path) -> pathlib.Path:
    """A copy of a synthetic SC-Depth layout without what a video gives none of: segmentation
    labels and GT depth (frames, cam.txt, pseudo depth and the scene lists stay)."""
    import shutil

    shutil.copytree(root / "training", out / "training",
                    ignore=shutil.ignore_patterns("label", "depth"))
    return out


@SMOKE_GROUP
def test_video_data_trains_with_photometric_validation_and_a_given_teacher(smoke_run, shared, tmp_path, capsys):
    """Data from a video (no labels, no GT depth): the run stops before training and says what to
    do; with --config.data.val_mode=photo and a trained teacher it runs stage 1 and stage 2,
    choosing the best epoch by the validation photometric loss; the teacher stage is skipped."""
    from borejax import train

    data = _video_like_dataset(train.dataset_root(train.load_config_file(SMOKE)), tmp_path / "video")
    teacher = smoke_run["workdir"] / "teacher" / "best"
    base = ["--config", SMOKE, "--config.data.kind=folder", f"--config.data.root={data}",
            "--config.stage1.steps_per_epoch=1", "--config.stage2.steps_per_epoch=1"]

    wd = tmp_path / "run"
    assert train.main(base + ["--workdir", str(wd)]) == 2
    err = capsys.readouterr().err
    assert str(data / "training") in err and "label" in err
    assert "--config.model.teacher_checkpoint=" in err and "--config.stage=stage1" in err
    assert not (wd / "teacher").exists()  # nothing trained
    assert train.main(base + ["--workdir", str(wd), "--config.stage=stage1"]) == 2
    err = capsys.readouterr().err
    assert "depth" in err and "--config.data.val_mode=photo" in err and not (wd / "stage1").exists()

    rc = train.main(base + ["--workdir", str(wd), "--config.data.val_mode=photo",
                            f"--config.model.teacher_checkpoint={teacher}"])
    out = capsys.readouterr().out
    assert rc == 0
    assert not (wd / "teacher").exists()
    s1 = json.loads((wd / "stage1" / "done.json").read_text())
    assert s1["best_metric_name"] == "photo" and s1["constant_val"] is None
    records = [json.loads(x) for x in (wd / "metrics.jsonl").read_text().splitlines()]
    val1 = [r for r in records if r["stage"] == "stage1" and r["kind"] == "val"]
    assert len(val1) == 2 and all("photo" in r and "abs_rel" not in r for r in val1)
    assert s1["best_metric"] == min(r["photo"] for r in val1) > 0
    # the untrained network's score is a different number: validation sees the weights
    assert s1["untrained_val"]["photo"] not in [r["photo"] for r in val1]
    s2 = json.loads((wd / "stage2" / "done.json").read_text())
    assert s2["best_metric_name"] == "photo" and np.isfinite(s2["best_metric"])
    assert all(r["semantic"] > 0 for r in records if r["stage"] == "stage2" and r["kind"] == "train")
    assert "stage1: best validation photometric loss" in out and "; untrained " in out
    assert (wd / "export" / "depthnet").is_dir() and (wd / "curves.png").stat().st_size > 1000


@SMOKE_GROUP
def test_wrong_init_checkpoint_fails_before_anything_trains(shared, tmp_path, capsys):
    """A model.init_depth that cannot start DepthNet stops the run before the teacher stage, as a
    wrong teacher_checkpoint does, not once stage 1 starts."""
    import jax
    import jax.numpy as jnp

    from borejax import checkpoint, train
    from borejax.models import SegNet, init_variables

    x = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    seg = init_variables(SegNet(num_classes=7, encoder="mpvit_tiny"), 3, x, train=False)
    seg_dir = checkpoint.save_variables(tmp_path / "seg", seg, {"model": "segnet", "encoder": "mpvit_tiny"})
    wd = tmp_path / "run"
    assert train.main(["--config", SMOKE, "--workdir", str(wd), f"--config.model.init_depth={seg_dir}"]) == 2
    err = capsys.readouterr().err
    assert str(seg_dir) in err and "--config.model.teacher_encoder=mpvit_micro" in err
    assert not (wd / "teacher").exists()


def test_teacher_checkpoint_is_a_segnet_or_its_encoder(tmp_path):
    """model.teacher_checkpoint takes the teacher stage's SegNet or an encoder alone (what
    tools/convert_checkpoint.py --model segnet_encoder writes); stage 2 gets the encoder either
    way, and a wrong model, encoder size or tree is refused with the folder's name."""
    import jax
    import jax.numpy as jnp

    from borejax import checkpoint, train
    from borejax.configs.default import get_config
    from borejax.models import MPViT, SegNet, encoder_config, init_variables

    x = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    seg = init_variables(SegNet(num_classes=7, encoder="mpvit_micro"), 3, x, train=False)
    enc = init_variables(MPViT(encoder_config("mpvit_micro")), 4, x, train=False)
    seg_dir = checkpoint.save_variables(tmp_path / "seg", seg, {"model": "segnet", "encoder": "mpvit_micro"})
    enc_dir = checkpoint.save_variables(tmp_path / "enc", enc, {"model": "segnet_encoder", "encoder": "mpvit_micro"})
    config = get_config()
    config.model.teacher_encoder = "mpvit_micro"
    for folder, want in ((seg_dir, {k: {"encoder": v["encoder"]} for k, v in seg.items()}),
                         (enc_dir, {k: {"encoder": v} for k, v in enc.items()})):
        config.model.teacher_checkpoint = str(folder)
        _assert_same_tree(train.teacher_vars(config, tmp_path), want)

    config.model.teacher_encoder = "mpvit_tiny_mlp4"
    with pytest.raises(train.TrainingError, match="--config.model.teacher_encoder=mpvit_micro"):
        train.teacher_vars(config, tmp_path)
    config.model.teacher_encoder = "mpvit_micro"
    bad = jax.tree_util.tree_map(lambda v: np.zeros((2,) + np.shape(v)), enc)
    bad_dir = checkpoint.save_variables(tmp_path / "bad", bad, {"model": "segnet_encoder"})
    depth_dir = checkpoint.save_variables(tmp_path / "depth", enc, {"model": "depthnet"})
    for folder, message in ((bad_dir, "has shape"), (depth_dir, "expected a teacher")):
        config.model.teacher_checkpoint = str(folder)
        with pytest.raises(train.TrainingError, match=message) as info:
            train.teacher_vars(config, tmp_path)
        assert str(folder) in str(info.value)


WORKER = textwrap.dedent(
    """
    import os, sys, json
    import numpy as np
    import jax
    sys.path.insert(0, {repo!r})
    from borejax import train
    from tests.train_step_case import build_case, run_one_step, run_reduction_step
    mode = sys.argv[1]
    if mode == "dist":
        train.maybe_initialize_distributed()
    case = build_case()
    out = {{}}
    if mode == "devices":
        out["one"] = run_one_step(case, jax.devices()[:1])
        out["all"] = run_one_step(case, jax.devices())
        out["n"] = jax.device_count()
        jax.config.update("jax_enable_x64", True)
        out["one64"] = run_one_step(case, jax.devices()[:1], float64=True)
    else:
        # The train step runs in float64 only (see the test); float32 gets the cheap reduction step.
        shard = (jax.process_index(), jax.process_count())
        out["reduce"] = run_reduction_step(case, jax.devices(), shard=shard)
        out["n"] = jax.device_count()
        jax.config.update("jax_enable_x64", True)
        out["all64"] = run_one_step(case, jax.devices(), shard=shard, float64=True)
    print("RESULT " + json.dumps(out))
    """
)


def _result(stdout: str) -> dict:
    line = [x for x in stdout.splitlines() if x.startswith("RESULT ")]
    assert line, stdout[-3000:]
    return json.loads(line[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def worker_script(shared):
    script = shared["base"] / "worker.py"
    script.write_text(WORKER.format(repo=str(REPO)))
    return script


@pytest.fixture(scope="module")
def four_devices(shared, worker_script):
    """One step on 1 of 4 forced host devices and on all 4, in one subprocess."""
    env = _env()
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    res = subprocess.run([sys.executable, str(worker_script), "devices"], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return _result(res.stdout)


@DEVICES_GROUP
def test_four_cpu_devices_equal_one_device(four_devices):
    assert four_devices["n"] == 4
    one, four = np.asarray(four_devices["one"]), np.asarray(four_devices["all"])
    assert one.size > 10 and np.all(np.isfinite(one))
    np.testing.assert_allclose(four, one, rtol=1e-5, atol=1e-6)


@DEVICES_GROUP
def test_two_processes_with_jax_distributed_agree(shared, worker_script, four_devices):
    import portpicker

    script = worker_script
    port = portpicker.pick_unused_port()
    procs = []
    for pid in range(2):
        env = _env()
        env.update(BOREJAX_COORDINATOR=f"127.0.0.1:{port}", BOREJAX_NUM_PROCESSES="2",
                   BOREJAX_PROCESS_ID=str(pid), JAX_PLATFORMS="cpu")
        procs.append(subprocess.Popen([sys.executable, str(script), "dist"], cwd=REPO, env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=600)
        assert p.returncode == 0, stderr[-3000:]
        outs.append(_result(stdout))
    assert outs[0]["n"] == outs[1]["n"] == 2
    for key in ("reduce", "all64"):
        np.testing.assert_array_equal(np.asarray(outs[0][key]), np.asarray(outs[1][key]))
    # The two-process global batch gives the single-device step's result. The train step is
    # compared in float64 only, where rounding cannot flip a ReLU or a bilinear cell
    # (run_one_step's docstring): in float32 the gradient norm of this case can move 2.5e-5
    # between equal computations, so a float32 comparison could only be coarse, and its two
    # compiles per process are not worth it. Float32 sharding of the train step is
    # the 4-device test's; float32 across processes is checked on the reduction step.
    np.testing.assert_allclose(np.asarray(outs[0]["all64"]), np.asarray(four_devices["one64"]),
                               rtol=1e-9, atol=1e-12)
    case = build_case()
    keys = sorted(case)
    means = [np.mean(case[k], dtype=np.float64) for k in keys]
    squares = [np.mean(np.square(case[k].astype(np.float64))) for k in keys]
    expected = means + squares + [0.5 + sum(means)] * 3
    np.testing.assert_allclose(np.asarray(outs[0]["reduce"]), expected, rtol=2e-6)


def test_stage1_starts_from_encoder_only_checkpoints(tmp_path):
    """An MPViT encoder alone (an ImageNet conversion) and a ResNet18 encoder alone (torchvision's)
    start DepthNet's and PoseNet's encoders; the decoders keep their fresh initialisation."""
    import jax
    import jax.numpy as jnp

    from borejax import checkpoint, train
    from borejax.models import MPViT, encoder_config, init_variables
    from borejax.models.posenet import ResnetEncoder
    from tests.train_step_case import config

    mpvit = init_variables(MPViT(encoder_config("mpvit_micro")), 5, jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32),
                           train=False)
    resnet = init_variables(ResnetEncoder(), 6, jax.ShapeDtypeStruct((1, 64, 64, 6), jnp.float32), train=False)
    enc_dir = checkpoint.save_variables(tmp_path / "mpvit", mpvit, {"model": "mpvit_micro", "encoder": "mpvit_micro"})
    pose_dir = checkpoint.save_variables(tmp_path / "resnet", resnet, {"model": "posenet_encoder"})

    cfg = config()
    cfg.model.init_depth, cfg.model.init_pose = str(enc_dir), str(pose_dir)

    _, _, fresh_params, fresh_stats = train.init_depth_pose(config(), 0, 64, 64)
    _, _, params, stats = train.init_depth_pose(cfg, 0, 64, 64)
    leaves = jax.tree_util.tree_leaves
    for got, want in ((params["depth"]["encoder"], mpvit["params"]), (stats["depth"]["encoder"], mpvit["batch_stats"]),
                      (params["pose"]["encoder"], resnet["params"]), (stats["pose"]["encoder"], resnet["batch_stats"]),
                      (params["depth"]["decoder"], fresh_params["depth"]["decoder"]),
                      (params["pose"]["decoder"], fresh_params["pose"]["decoder"])):
        _assert_same_tree(got, want)
    # the loaded encoder differs from the fresh one: the test can tell them apart
    for loaded, fresh in ((params["depth"]["encoder"], fresh_params["depth"]["encoder"]),
                          (params["pose"]["encoder"], fresh_params["pose"]["encoder"])):
        assert any(not np.array_equal(a, b) for a, b in zip(leaves(loaded), leaves(fresh)))

    # an encoder of another size is refused with the folder's name
    bad = jax.tree_util.tree_map(lambda x: x, mpvit)
    first = sorted(bad["params"])[0]
    bad["params"][first] = jax.tree_util.tree_map(lambda x: np.zeros((1,) + np.shape(x)), bad["params"][first])
    bad_dir = checkpoint.save_variables(tmp_path / "bad", bad, {"model": "mpvit_micro", "encoder": "mpvit_micro"})
    cfg.model.init_depth = str(bad_dir)
    with pytest.raises(train.TrainingError, match=str(bad_dir)):
        train.init_depth_pose(cfg, 0, 64, 64)

    # a SegNet (a teacher stage's best) with the depth encoder's architecture starts it
    from borejax.models import SegNet
    seg = init_variables(SegNet(num_classes=7, encoder="mpvit_micro"), 7,
                         jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32), train=False)
    seg_dir = checkpoint.save_variables(tmp_path / "seg", seg, {"model": "segnet", "encoder": "mpvit_micro",
                                                                "num_classes": 7})
    cfg.model.init_depth = str(seg_dir)
    _, _, params, stats = train.init_depth_pose(cfg, 0, 64, 64)
    for got, want in ((params["depth"]["encoder"], seg["params"]["encoder"]),
                      (stats["depth"]["encoder"], seg["batch_stats"]["encoder"]),
                      (params["depth"]["decoder"], fresh_params["depth"]["decoder"])):
        _assert_same_tree(got, want)
    # ... and one with another encoder is refused, naming the flag that trains a matching one
    other = checkpoint.save_variables(tmp_path / "seg4", seg, {"model": "segnet", "encoder": "mpvit_tiny_mlp4"})
    cfg.model.init_depth = str(other)
    with pytest.raises(train.TrainingError, match="teacher_encoder=mpvit_micro"):
        train.init_depth_pose(cfg, 0, 64, 64)
