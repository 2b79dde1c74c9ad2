"""BoRe-Depth training: semantic teacher, stage 1 (view + geometry + boundary), stage 2 (+ semantic).

Examples::

    python -m borejax.train                                   # synthetic default, all stages
    python -m borejax.train --config configs/smoke.py --workdir /tmp/smoke
    python -m borejax.train --config configs/nyu.py --workdir runs/nyu \\
        --config.data.root=/data/nyu_sc --config.stage=stage1
    python -m borejax.train --config configs/smoke.py --help  # that config's fields and values

Reads the dataset named by the config (the built-in synthetic one is generated on first use);
writes into the workdir: `<stage>/checkpoints` (orbax, latest, for exact resume),
`<stage>/best` (best-by-validation-AbsRel weights, or by the validation photometric loss with
`--config.data.val_mode=photo` for data without GT depth; `borejax.checkpoint` format),
`export/depthnet` and `export/posenet` (the final best weights, for infer / evaluate / export),
`metrics.jsonl`, TensorBoard events under `tb/`, and `curves.png`. Running again with the same
workdir resumes where it stopped, with the same next batch; a finished run exits at once.
"""

from __future__ import annotations

if __name__ == "__main__":  # first, before JAX loads: the loader, glibc and XLA read their settings at start-up
    from borejax import runtime

    runtime.program_defaults(allocator=True, cache=True)

import dataclasses
import json
import math
import os
import pathlib
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import orbax.checkpoint as ocp
from tqdm import tqdm

from borejax import checkpoint as bj_checkpoint
from borejax import config_cli, losses, ops, runtime, steps
from borejax.config_cli import DEFAULT_CONFIG, config_fields, load_config_file  # noqa: F401 (re-exported)
from borejax.models import DepthNet, PoseNet, SegNet, init_variables
from borejax.models.mpvit import ENCODER_CONFIGS
from borejax.parallel import ShardedStep, make_mesh, maybe_initialize_distributed, to_host
from borejax.steps import make_optimizer, with_learning_rate
from borejax.train_data import check_dataset, dataset_root
from borejax.train_log import STAGE_COLORS, Logger, curves_figure, exported_stage, format_row, plot_curves  # noqa: F401
from borejax.train_log import summary_lines
from borejax.validate import VAL_METRICS, make_validator

PyTree = Any
DEFAULT_WORKDIR = "runs/default"


class TrainingError(RuntimeError):
    """A failure the user must act on (non-finite loss, bad config, a checkpoint that does not fit)."""


# --------------------------------------------------------------------------------------------
# the stages, as data

@dataclasses.dataclass(frozen=True)
class Stage:
    """One training stage: what trains, on which objective, from what, for how long."""

    name: str
    nets: tuple[str, ...]  # the networks it trains (keys of `make_nets`)
    weights: losses.LossWeights | None  # the depth objective; None: segmentation cross-entropy
    teacher: bool = False  # adds ε·L_sem against the frozen teacher encoder
    starts_from: str | None = None  # the stage whose best weights it starts from
    epochs: int = 1
    steps_per_epoch: int = 0  # 0: one pass over the training samples
    lr: float = 1e-4

    @property
    def depth(self) -> bool:  # trains depth and pose: validated each epoch, best by validation
        return "depth" in self.nets


STAGES = ("teacher", "stage1", "stage2")


def plan_stages(config: ml_collections.ConfigDict) -> dict[str, Stage]:
    """BoRe-Depth's three stages with the config's loss and per-stage schedule."""
    weights = losses.LossWeights.from_mapping(dict(config.loss))
    stages = (Stage("teacher", ("seg",), None),
              Stage("stage1", ("depth", "pose"), dataclasses.replace(weights, semantic=0.0)),
              Stage("stage2", ("depth", "pose"), weights, teacher=True, starts_from="stage1"))
    return {s.name: dataclasses.replace(s, **dict(config[s.name])) for s in stages}


# --------------------------------------------------------------------------------------------
# networks and the weights they start from

def make_nets(config, names=("depth", "pose")) -> dict:
    """The networks by name, built in this one place, with the op set `model.fast_cpu_ops` selects."""
    kw = {"ops": ops.for_backend(config.model.fast_cpu_ops)}
    build = {"depth": lambda: DepthNet(encoder=config.model.encoder, **kw), "pose": lambda: PoseNet(**kw),
             "seg": lambda: SegNet(num_classes=config.model.num_classes, encoder=config.model.teacher_encoder, **kw)}
    return {name: build[name]() for name in names}


# Converted encoder-only checkpoints (tools/convert_checkpoint.py --model NAME) that start DepthNet's
# encoder: an MPViT (ImageNet or MMSegmentation); PoseNet's is torchvision's ResNet18 ("posenet_encoder").
DEPTH_ENCODER_MODELS = (*sorted(ENCODER_CONFIGS), "segnet_encoder")


def _fits(path, loaded: PyTree, fresh: PyTree, what: str, hint: str = "") -> PyTree:
    """`loaded` itself once `bj_checkpoint.check_fits` passes, else a TrainingError."""
    try:
        bj_checkpoint.check_fits(path, loaded, fresh, what, hint)
    except bj_checkpoint.MismatchError as exc:
        raise TrainingError(str(exc)) from None
    return loaded


def _encoder_of(variables: PyTree) -> PyTree:
    """A network's encoder sub-trees: {"params": params["encoder"], "batch_stats": ...}."""
    return {k: v["encoder"] for k, v in variables.items() if isinstance(v, dict) and "encoder" in v}


def _load_init(path: str, fresh: PyTree, what: str, encoder_models: tuple[str, ...], encoder: str | None = None):
    """Converted weights to start `what` from: the whole network, or its encoder alone (the
    paper's start from ImageNet), which replaces the fresh encoder and keeps the fresh decoder.
    DepthNet also starts from a SegNet's encoder (a teacher stage's best with the depth encoder's
    architecture): segmentation on the data's own labels, where no ImageNet weights exist."""
    loaded, meta = bj_checkpoint.load_variables(path)
    if what == "depthnet" and meta.get("model") == "segnet":
        if meta.get("encoder") != encoder:
            raise TrainingError(f"{path}: a SegNet with a {meta.get('encoder')} encoder, but model.encoder is "
                                f"{encoder!r}; only its encoder starts DepthNet, so they must match (train "
                                f"that teacher with --config.model.teacher_encoder={encoder})")
        loaded, meta = _encoder_of(loaded), {**meta, "model": encoder}
    if meta.get("model") not in encoder_models:
        _fits(path, loaded, fresh, f"a {what} of this config (metadata {meta})",
              f"convert with tools/convert_checkpoint.py --model {what}")
        return jax.tree_util.tree_map(jnp.asarray, loaded)
    encoder_vars = _fits(path, loaded, _encoder_of(fresh), f"a {what} encoder (metadata {meta})",
                         f"convert with tools/convert_checkpoint.py --model {meta['model']}")
    return {k: {**v, "encoder": jax.tree_util.tree_map(jnp.asarray, encoder_vars[k])} for k, v in fresh.items()}


def init_depth_pose(config, seed: int, height: int, width: int):
    """(depth net, pose net, params, batch_stats): fresh, or from model.init_depth / init_pose."""
    nets = make_nets(config)
    x = jax.ShapeDtypeStruct((1, height, width, 3), jnp.float32)
    dv = init_variables(nets["depth"], seed, x, train=False)
    pv = init_variables(nets["pose"], seed + 1, x, x, train=False)
    if config.model.init_depth:
        dv = _load_init(config.model.init_depth, dv, "depthnet", DEPTH_ENCODER_MODELS, config.model.encoder)
    if config.model.init_pose:
        pv = _load_init(config.model.init_pose, pv, "posenet", ("posenet_encoder",))
    params = {"depth": dv["params"], "pose": pv["params"]}
    stats = {"depth": dv.get("batch_stats", {}), "pose": pv.get("batch_stats", {})}
    return nets["depth"], nets["pose"], params, stats


def teacher_vars(config, workdir: pathlib.Path) -> PyTree:
    """The frozen teacher's encoder variables, {"params": {"encoder": ...}, "batch_stats": ...}:
    from a trained SegNet (the teacher stage's, or model.teacher_checkpoint) or from an encoder
    alone (tools/convert_checkpoint.py --model segnet_encoder); stage 2 only runs SegNet.encode."""
    path = config.model.teacher_checkpoint or (workdir / "teacher" / "best")
    if not pathlib.Path(path).exists():
        raise TrainingError(f"stage2 needs the semantic teacher, but {path} does not exist: run "
                            f"--config.stage=teacher first or set model.teacher_checkpoint")
    try:
        loaded, meta = bj_checkpoint.load_variables(path)
    except (FileNotFoundError, ValueError) as exc:
        raise TrainingError(f"model.teacher_checkpoint {path}: {exc}") from None
    name = config.model.teacher_encoder
    if meta.get("model") not in (*DEPTH_ENCODER_MODELS, "segnet"):
        raise TrainingError(f"{path}: holds a {meta.get('model')!r} model, expected a teacher: 'segnet' (the "
                            f"teacher stage's) or an encoder ('segnet_encoder', tools/convert_checkpoint.py)")
    if meta.get("encoder") and meta["encoder"] != name:
        raise TrainingError(f"{path}: a {meta['encoder']} teacher, but model.teacher_encoder is {name!r}: "
                            f"set --config.model.teacher_encoder={meta['encoder']}")
    seg = make_nets(config, ("seg",))["seg"]
    fresh = _encoder_of(jax.eval_shape(lambda: seg.init(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3)),
                                                        train=False)))
    encoder = _encoder_of(loaded) if meta.get("model") == "segnet" else loaded
    encoder = _fits(path, encoder, fresh, f"a {name} teacher encoder (metadata {meta})",
                    "convert with tools/convert_checkpoint.py --model segnet_encoder")
    return {k: {"encoder": jax.tree_util.tree_map(jnp.asarray, v)} for k, v in encoder.items()}


def _best_path(workdir: pathlib.Path, stage: Stage, net: str) -> pathlib.Path:
    """Where a stage keeps a net's best weights: `best` itself for a one-net stage (the teacher's
    SegNet), else `best/depthnet`, `best/posenet`."""
    best = workdir / stage.name / "best"
    return best if len(stage.nets) == 1 else best / {"depth": "depthnet", "pose": "posenet"}[net]


def _net_metadata(net: str, config, stage: Stage) -> dict:
    if net == "seg":
        return {"model": "segnet", "encoder": config.model.teacher_encoder, "num_classes": config.model.num_classes}
    meta = {"model": {"depth": "depthnet", "pose": "posenet"}[net], "height": config.data.height,
            "width": config.data.width, "stage": stage.name}
    return {**meta, "encoder": config.model.encoder} if net == "depth" else meta


def save_best(workdir: pathlib.Path, stage: Stage, state, config) -> None:
    if jax.process_index() != 0:
        return
    host = to_host({"params": state.params, "batch_stats": state.batch_stats})
    for net in stage.nets:
        bj_checkpoint.save_variables(_best_path(workdir, stage, net),
                                     {k: host[k][net] for k in ("params", "batch_stats")},
                                     _net_metadata(net, config, stage))


def initial_variables(stage: Stage, stages: dict, config, workdir: pathlib.Path) -> tuple[PyTree, PyTree]:
    """(params, batch_stats) keyed by net: fresh (or model.init_*), or the best weights of the
    stage it starts from."""
    h, w = config.data.height, config.data.width
    if not stage.depth:
        v = init_variables(make_nets(config, stage.nets)["seg"], config.seed,
                           jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32), train=False)
        return {"seg": v["params"]}, {"seg": v.get("batch_stats", {})}
    _, _, params, stats = init_depth_pose(config, config.seed + 10, h, w)
    if stage.starts_from is None:
        return params, stats
    source = stages[stage.starts_from]
    if not _best_path(workdir, source, "depth").exists():
        if config.model.init_depth and config.model.init_pose:
            return params, stats
        raise TrainingError(f"{stage.name} starts from the best {source.name} weights, but "
                            f"{workdir / source.name / 'best'} does not exist: run --config.stage={source.name} "
                            f"first (same workdir) or set model.init_depth/init_pose")
    for net in stage.nets:
        path = _best_path(workdir, source, net)
        best = _fits(path, bj_checkpoint.load_variables(path)[0], {"params": params[net], "batch_stats": stats[net]},
                     f"this config's {net} net")
        params[net], stats[net] = best["params"], best.get("batch_stats", {})
    return params, stats


# --------------------------------------------------------------------------------------------
# one stage: set up, restore, loop, save

def run_stage(stage: Stage, stages: dict, config, workdir: pathlib.Path, root: pathlib.Path, mesh, logger: Logger,
              given_teacher: PyTree = None) -> dict:
    """Trains one stage to its end (resuming from its latest checkpoint); returns its summary."""
    from borejax.data import pipeline
    from borejax.data.io import write_json  # cv2 behind it: not at import time

    stage_dir = workdir / stage.name
    if (stage_dir / "done.json").exists():
        summary = json.loads((stage_dir / "done.json").read_text())
        print(f"[{stage.name}] already finished (best {summary.get('best_metric')}); skipping", flush=True)
        return summary
    stage_dir.mkdir(parents=True, exist_ok=True)
    pid = jax.process_index()
    if config.batch_size % mesh.size != 0:
        raise TrainingError(f"config.batch_size={config.batch_size} is not divisible by the {mesh.size} devices")

    # ---- data
    loader = pipeline.TrainLoader(
        root, height=config.data.height, width=config.data.width, batch_size=config.batch_size, seed=config.seed,
        frame_k=config.data.frame_k, num_refs=config.data.num_refs, pseudo_dir=config.data.pseudo_dir,
        with_labels=not stage.depth, augment=config.data.augment, num_workers=config.data.num_workers,
        shard_index=pid, shard_count=jax.process_count())
    steps_per_epoch = stage.steps_per_epoch or loader.steps_per_epoch
    total_steps = stage.epochs * steps_per_epoch

    # ---- networks, state, update step
    nets = make_nets(config, stage.nets)
    params, stats = initial_variables(stage, stages, config, workdir)
    state = steps.TrainState.create(params, stats, make_optimizer(stage.lr, config))
    teacher = (given_teacher or teacher_vars(config, workdir)) if stage.teacher else None
    if stage.teacher:
        step_fn = steps.make_depth_step(nets["depth"], nets["pose"], stage.weights, make_nets(config, ("seg",))["seg"])
    elif stage.depth:
        step_fn = steps.make_depth_step(nets["depth"], nets["pose"], stage.weights)
    else:
        step_fn = steps.make_teacher_step(nets["seg"])
    sharded = ShardedStep(step_fn, mesh)
    rng = jax.random.fold_in(jax.random.PRNGKey(config.seed), STAGES.index(stage.name))
    metric = VAL_METRICS[config.data.val_mode] if stage.depth else None
    validator = make_validator(config, root, nets, stage.weights) if stage.depth else None

    # ---- restore
    ckpt_dir = (stage_dir / "checkpoints").resolve()
    mngr = checkpoint_manager(ckpt_dir)
    meta = {"epoch": 0, "best_metric": None, "best_epoch": None, "metric": metric}
    start = mngr.latest_step() or 0
    if start:
        state, meta = _restore(mngr, start, state, stage, ckpt_dir)
        if meta.get("metric", "abs_rel") != metric:  # its best so far is another quantity
            mode = {v: k for k, v in VAL_METRICS.items()}.get(meta.get("metric", "abs_rel"))
            raise TrainingError(f"[{stage.name}] {ckpt_dir} was validated with data.val_mode={mode!r}: resume "
                                f"with that --config.data.val_mode, or start a new workdir")
        print(f"[{stage.name}] resumed from step {start} of {total_steps} ({stage_dir / 'checkpoints'})", flush=True)
    state = sharded.put_replicated(state)
    teacher = sharded.put_replicated(teacher) if teacher is not None else None

    def save(step: int) -> None:
        mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
                  force=True)
        mngr.wait_until_finished()

    # ---- references: what "it learns" is measured against (a depth stage from scratch only)
    if validator is not None and stage.starts_from is None and start == 0 and pid == 0:
        val, _ = validator(state, baseline=True)
        const = val.pop("constant", None)  # photometric validation has none
        meta["untrained_val"], meta["constant_val"] = val, const
        for kind, values in (("untrained", val), ("constant prediction", const)):
            if values is not None:
                logger.scalars(stage.name, 0, values, kind="val_" + kind.split()[0])
                print(format_row(stage.name, 0, values, f"validation ({kind})"), flush=True)

    # ---- loop
    bar = tqdm(total=total_steps, initial=start, desc=stage.name, disable=pid != 0, dynamic_ncols=True,
               file=sys.stdout)
    t0 = time.time()
    batches = loader.iterate(start)
    try:
        for step in range(start, total_steps):
            state, m = sharded(state, sharded.put_batch(next(batches)), jax.random.fold_in(rng, step), teacher)
            m = {k: float(v) for k, v in to_host(m).items()}
            if not (math.isfinite(m["loss"]) and math.isfinite(m["grad_norm"])):
                raise TrainingError(
                    f"[{stage.name}] non-finite loss or gradient at step {step} ({m}); stopped. The last good "
                    f"checkpoint is kept in {stage_dir / 'checkpoints'} (step {mngr.latest_step()}).")
            bar.update(1)
            bar.set_postfix(loss=f"{m['loss']:.4f}")
            if step % config.log_every == 0 or step == total_steps - 1:
                logger.scalars(stage.name, step, m)
            epoch_end = (step + 1) % steps_per_epoch == 0
            if epoch_end:
                meta["epoch"] = (step + 1) // steps_per_epoch
                if validator is not None and pid == 0:  # ---- evaluate (process 0, host copies)
                    val, shown = validator(state)
                    logger.scalars(stage.name, step, val, kind="val")
                    logger.images(stage.name, step, shown)
                    tqdm.write(format_row(stage.name, meta["epoch"], val), file=sys.stdout)
                    if meta["best_metric"] is None or val[metric] < meta["best_metric"]:
                        meta.update(best_metric=float(val[metric]), best_epoch=meta["epoch"], best_val=val)
                        save_best(workdir, stage, state, config)
            if epoch_end or (step + 1) % config.checkpoint_every == 0:
                save(step + 1)
    finally:
        bar.close()
        if hasattr(batches, "close"):
            batches.close()

    # ---- save
    if meta["best_metric"] is None:  # not validated: the last weights are the best
        save_best(workdir, stage, state, config)
    summary = {"stage": stage.name, "steps": total_steps, "best_metric": meta["best_metric"],
               "best_metric_name": metric, "best_epoch": meta["best_epoch"], "best_val": meta.get("best_val"),
               "untrained_val": meta.get("untrained_val"), "constant_val": meta.get("constant_val"),
               "seconds_this_run": time.time() - t0, "compiles": sharded.cache_size()}
    mngr.close()
    if pid == 0:
        write_json(stage_dir / "done.json", summary)
    return summary


def checkpoint_manager(directory: pathlib.Path) -> ocp.CheckpointManager:
    """A stage's latest checkpoint: "state" (the TrainState) and "meta" (JSON); handlers named, so a
    new process reads the saved tree's shapes before restoring. Synchronous saves: the loop waits
    anyway, and async ones logged orbax's "waiting for previous save" into the progress bar."""
    return ocp.CheckpointManager(
        directory, options=ocp.CheckpointManagerOptions(max_to_keep=1, create=True, enable_async_checkpointing=False),
        item_handlers={"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()})


def _restore(mngr, step: int, state, stage: Stage, ckpt_dir: pathlib.Path):
    """(state, meta) from the stage's latest checkpoint, once its variables fit this config's."""
    saved = mngr.item_metadata(step)["state"]
    for key in ("params", "batch_stats"):
        _fits(ckpt_dir / str(step), saved[key], getattr(state, key), f"the {key} of this config's {stage.name}",
              "resume with the config that wrote it, or start a new workdir")
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, state)
    restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                          meta=ocp.args.JsonRestore()))
    state = state.replace(**{k: getattr(restored.state, k) for k in ("step", "params", "batch_stats", "opt_state")})
    return state.replace(opt_state=with_learning_rate(state.opt_state, stage.lr)), dict(restored.meta)


# --------------------------------------------------------------------------------------------
# entry points

def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> dict:
    """Runs the configured stages in `workdir` (resuming) and returns a summary per stage."""
    workdir = pathlib.Path(workdir).expanduser().resolve()
    stages = plan_stages(config)
    if config.stage != "all" and config.stage not in stages:
        raise TrainingError(f"--config.stage={config.stage!r}: expected 'all' or one of {STAGES}")
    if config.data.val_mode not in VAL_METRICS:
        raise TrainingError(f"--config.data.val_mode={config.data.val_mode!r}: expected one of {sorted(VAL_METRICS)}")
    run = [stages[config.stage]] if config.stage != "all" else list(stages.values())
    if config.stage == "all" and config.model.teacher_checkpoint:
        run = [s for s in run if s.depth]  # the given teacher replaces that stage
    workdir.mkdir(parents=True, exist_ok=True)
    if jax.process_index() == 0:
        (workdir / "config.json").write_text(config.to_json_best_effort(indent=2))
    root = dataset_root(config)
    print(f"dataset: {root}", flush=True)
    check_dataset(config, root, run, workdir)
    # Checkpoints a later stage reads are checked now, not after the stages before it have trained.
    given_teacher = None
    if config.model.teacher_checkpoint and any(s.teacher for s in run):
        given_teacher = teacher_vars(config, workdir)
        print(f"teacher: not trained; stage 2 uses {config.model.teacher_checkpoint}", flush=True)
    if (config.model.init_depth or config.model.init_pose) and any(
            s.depth and not (workdir / s.name / "done.json").exists() for s in run):
        init_depth_pose(config, config.seed + 10, config.data.height, config.data.width)
    mesh = make_mesh()
    logger = Logger(workdir, active=jax.process_index() == 0)
    try:
        results = {s.name: run_stage(s, stages, config, workdir, root, mesh, logger, given_teacher) for s in run}
    finally:
        logger.close()
    last = exported_stage(results)
    if last and jax.process_index() == 0:
        bj_checkpoint.copy_into_place(workdir / last / "best", workdir / "export")
        plot_curves(workdir)
    return results


def main(argv=None) -> int:
    from borejax.data import check_not_starting_worker

    check_not_starting_worker("borejax.train.main")  # in a data-loader worker: stop before any work
    try:
        parsed = config_cli.parse(sys.argv[1:] if argv is None else list(argv), doc=__doc__, workdir=DEFAULT_WORKDIR)
    except config_cli.UsageError as exc:  # each message names the flag or file
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if parsed is None:  # --help
        return 0
    config, workdir = parsed
    maybe_initialize_distributed()
    try:
        results = train_and_evaluate(config, workdir)
    except (TrainingError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for line in summary_lines(results, pathlib.Path(workdir).expanduser().resolve()):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
