"""The training configs (configs/) and their command line (borejax.config_cli): every default in
configs/default.py, variants that change only what differs, `c.loss` built from LossWeights and
reaching the loss, errors that name the file and field, the one checkpoint-compatibility check."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "configs" / "smoke.py")
NAMES = ("default", "smoke", "nyu", "kitti", "teacher", "stage1", "stage2")


def _fields(config) -> dict:
    from borejax.config_cli import config_fields

    return dict(config_fields(config))


def test_default_holds_lossweights_fields_and_no_dead_ones():
    from borejax import train
    from borejax.configs import default
    from borejax.losses import LossWeights

    c = default.get_config()
    assert dict(c.loss) == dataclasses.asdict(LossWeights())  # every weight and switch, its default
    assert "lr" not in c.optim  # each stage's lr is the one read
    assert c.model.fast_cpu_ops is True
    stages = train.plan_stages(c)
    for name in ("teacher", "stage1", "stage2"):
        assert (stages[name].epochs, stages[name].steps_per_epoch, stages[name].lr) == \
            (c[name].epochs, c[name].steps_per_epoch, c[name].lr)


@pytest.mark.parametrize("name", NAMES)
def test_each_config_says_its_command_and_changes_only_what_differs(name):
    from borejax import config_cli
    from borejax.configs import default

    doc = config_cli.shipped_configs()[name].read_text().split('"""')[1]
    assert "python -m borejax.train" in doc
    if name != "default":
        assert f"--config configs/{name}.py" in doc
    base, mine = _fields(default.get_config()), _fields(config_cli.load_config_file(name))
    assert set(mine) == set(base)
    changed = {k for k in base if base[k] != mine[k]}
    if name in ("teacher", "stage1", "stage2"):
        assert changed == {"stage"} and mine["stage"] == name


def test_a_loss_switch_on_the_command_line_reaches_the_loss(capsys):
    """--config.loss.use_ssim=False ends in the stages' LossWeights and changes L_view to the L1-only
    loss; the optional int field takes a value too."""
    from borejax import config_cli, losses, train

    config, _ = config_cli.parse(["--config", SMOKE, "--config.loss.use_ssim=False",
                                  "--config.loss.normal_rank_max_anchors=64"], doc="", workdir="w")
    stages = train.plan_stages(config)
    assert not stages["stage1"].weights.use_ssim and not stages["stage2"].weights.use_ssim
    assert stages["stage1"].weights.normal_rank_max_anchors == 64
    assert stages["stage1"].weights.semantic == 0 and stages["stage2"].weights.semantic == config.loss.semantic

    rng = np.random.default_rng(0)
    tgt, ref = (rng.uniform(0, 1, (1, 32, 32, 3)).astype(np.float32) for _ in range(2))
    depth = rng.uniform(1, 2, (2, 1, 32, 32, 1)).astype(np.float32)
    pose = np.array([[0.01, 0, 0, 0, 0.01, 0]], np.float32)
    K = np.array([[[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]]], np.float32)
    args = (tgt, [ref], depth[0], [depth[1]], [pose], [-pose], K)

    def photo(weights):
        return float(losses.total_loss(*args, pseudo_depth=depth[0], weights=weights)[1]["photo"])

    l1_only, _, _ = losses.photo_and_geometry_loss(*args, use_ssim=False)
    assert photo(stages["stage1"].weights) == pytest.approx(float(l1_only), rel=1e-6)
    assert photo(losses.LossWeights()) != pytest.approx(float(l1_only), rel=1e-3)


def test_misspelt_field_is_clearer_than_config_flags_own_error():
    """ml_collections' config_flags reports a misspelt override as a bare AttributeError that names
    neither the config file nor the whole field; ours names both and the closest fields."""
    from absl import flags
    from ml_collections import config_flags

    from borejax import config_cli

    config = config_cli.load_config_file(SMOKE)
    argv = ["prog", "--config.loss.use_ssimm=False"]
    with pytest.raises(AttributeError) as theirs:
        config_flags.DEFINE_config_dict("config", config, flag_values=flags.FlagValues(), sys_argv=argv)
    assert SMOKE not in str(theirs.value) and "loss.use_ssim" not in str(theirs.value)
    for arg in argv[1:] + ["--noconfig.loss.use_ssimm"]:
        with pytest.raises(config_cli.UsageError) as ours:
            config_cli.parse([arg], doc="", workdir="w")
        assert "default.py has no field 'loss.use_ssimm'; did you mean loss.use_ssim" in str(ours.value)
    # the bool flag's absl forms work
    config, _ = config_cli.parse(["--noconfig.loss.auto_mask"], doc="", workdir="w")
    assert config.loss.auto_mask is False


def test_check_fits_names_the_file_the_first_mismatches_and_the_hint():
    from borejax import checkpoint

    fresh = {"params": {"a": np.zeros((2, 3)), "b": {"c": np.zeros(4), "d": np.zeros(1), "e": np.zeros(1)}}}
    checkpoint.check_fits("ck", fresh, fresh, "X")  # fits: no error
    loaded = {"params": {"a": np.zeros((2, 2)), "b": {"c": np.zeros(4)}, "z": np.zeros(1)}}
    with pytest.raises(checkpoint.MismatchError) as info:
        checkpoint.check_fits("/some/ck", loaded, fresh, "a DepthNet", "convert with tools/convert_checkpoint.py")
    assert str(info.value) == ("/some/ck: variables do not fit a DepthNet: missing params/b/d (+1 more); "
                               "unexpected params/z; params/a has shape (2, 2), expected (2, 3); "
                               "convert with tools/convert_checkpoint.py")
    assert isinstance(info.value, ValueError)


def test_resume_with_another_config_is_refused_naming_the_checkpoint(tmp_path):
    """A stage's latest orbax checkpoint must fit the state this config builds (the same check)."""
    import jax.numpy as jnp
    import orbax.checkpoint as ocp

    from borejax import steps, train
    from borejax.configs import default

    config = default.get_config()
    tx = train.make_optimizer(1e-3, config)
    saved = steps.TrainState.create({"seg": {"w": jnp.ones((2, 3))}}, {"seg": {}}, tx)
    mngr = train.checkpoint_manager(tmp_path)
    mngr.save(1, args=ocp.args.Composite(state=ocp.args.StandardSave(saved), meta=ocp.args.JsonSave({"epoch": 0})))
    mngr.close()
    mngr = train.checkpoint_manager(tmp_path)  # as a new process sees it
    teacher = train.plan_stages(config)["teacher"]
    state, meta = train._restore(mngr, 1, saved, teacher, tmp_path)
    assert meta == {"epoch": 0} and int(state.step) == 0
    other = steps.TrainState.create({"seg": {"w": jnp.ones((2, 4))}}, {"seg": {}}, tx)
    with pytest.raises(train.TrainingError, match=f"{tmp_path / '1'}: variables do not fit .* seg/w has shape"):
        train._restore(mngr, 1, other, teacher, tmp_path)
