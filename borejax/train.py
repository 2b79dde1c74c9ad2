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

    runtime.program_defaults(allocator=True)

import functools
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
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import NamedSharding, PartitionSpec as P
from tqdm import tqdm

from borejax import checkpoint as bj_checkpoint
from borejax import losses, ops, runtime, steps
from borejax.models import MPViT, DepthNet, PoseNet, SegNet, encoder_config, init_variables
from borejax.models.mpvit import ENCODER_CONFIGS

PyTree = Any
DEFAULT_CONFIG = "default"  # a config shipped with borejax (configs/, installed as borejax.configs)
DEFAULT_WORKDIR = "runs/default"
STAGES = ("teacher", "stage1", "stage2")


class TrainingError(RuntimeError):
    """A failure the user must act on (non-finite loss, bad config)."""


# --------------------------------------------------------------------------------------------
# setup

def maybe_initialize_distributed(environ=None, initialize=None) -> str | None:
    """Multi-host: under SLURM (srun) or Open MPI (mpirun) with several processes JAX finds the
    cluster itself; elsewhere the user starts each process with BOREJAX_COORDINATOR (host:port),
    BOREJAX_NUM_PROCESSES and BOREJAX_PROCESS_ID. One process needs nothing. Returns the launcher
    (`runtime.distributed_launch`)."""
    environ = os.environ if environ is None else environ
    initialize = _initialize_distributed if initialize is None else initialize
    launch = runtime.distributed_launch(environ)
    if launch is None:
        return None
    if launch == "borejax":
        initialize(coordinator_address=environ["BOREJAX_COORDINATOR"],
                   num_processes=int(environ["BOREJAX_NUM_PROCESSES"]),
                   process_id=int(environ["BOREJAX_PROCESS_ID"]))
    else:
        initialize()
    return launch


def _initialize_distributed(**kwargs) -> None:
    # Cross-process collectives on CPU need gloo; the setting is ignored by other backends. (Asking
    # jax for its backend here would initialise it, which must not happen before initialize().)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)


def to_host(tree: PyTree) -> PyTree:
    """Replicated global arrays -> numpy; works with several processes, where a replicated
    array is not fully addressable and `jax.device_get` refuses it."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)
    return jax.tree_util.tree_map(one, tree)


def make_mesh(devices=None) -> jax.sharding.Mesh:
    devices = np.asarray(devices if devices is not None else jax.devices())
    return jax.sharding.Mesh(devices, ("data",))


def loss_weights(config: ml_collections.ConfigDict, stage: str) -> losses.LossWeights:
    kw = dict(config.loss)
    if stage != "stage2":
        kw["semantic"] = 0.0
    return losses.LossWeights.from_mapping(kw)


def dataset_root(config: ml_collections.ConfigDict) -> pathlib.Path:
    if config.data.kind == "synthetic":
        import hashlib

        from borejax.data import synthetic
        synth = synthetic.SyntheticConfig(**dict(config.data.synthetic))
        root = pathlib.Path(config.data.root).expanduser() if config.data.root else synthetic.default_cache_dir()
        if synth != synthetic.BUILTIN:
            # Non-default sizes (e.g. the smoke config) live beside the default set, never over it.
            root = root.with_name(f"{root.name}-{hashlib.sha1(synth.to_json().encode()).hexdigest()[:10]}")
        return synthetic.ensure_default_dataset(root, config=synth)
    if config.data.kind == "folder":
        if not config.data.root:
            raise TrainingError("config.data.root is empty: set --config.data.root=/path/to/sc_depth_layout")
        root = pathlib.Path(config.data.root).expanduser()
        if not root.is_dir():
            raise TrainingError(f"config.data.root={root} is not a directory")
        return root
    raise TrainingError(f"config.data.kind={config.data.kind!r}: expected 'synthetic' or 'folder'")


# --------------------------------------------------------------------------------------------
# the jitted step, sharded over ("data",)

class ShardedStep:
    """Jits a step once with donated state, replicated params and a batch split over devices."""

    def __init__(self, step_fn, mesh: jax.sharding.Mesh):
        self.mesh = mesh
        self.replicated = NamedSharding(mesh, P())
        self.data = NamedSharding(mesh, P("data"))
        self._fn = jax.jit(step_fn, in_shardings=(self.replicated, self.data, self.replicated, self.replicated),
                           out_shardings=(self.replicated, self.replicated), donate_argnums=(0,))

    def put_batch(self, local_batch: dict) -> dict:
        """Per-process numpy batch -> global arrays sharded on the batch axis."""
        return {k: jax.make_array_from_process_local_data(self.data, np.asarray(v))
                for k, v in local_batch.items() if isinstance(v, np.ndarray)}

    def put_replicated(self, tree: PyTree) -> PyTree:
        return jax.device_put(tree, self.replicated)

    def __call__(self, state, batch, rng, teacher_vars):
        return self._fn(state, batch, rng, teacher_vars)

    def cache_size(self) -> int:
        return self._fn._cache_size()


# --------------------------------------------------------------------------------------------
# variables

def init_depth_pose(config, seed: int, height: int, width: int):
    op_set = ops.for_backend(getattr(config.model, "fast_cpu_ops", True))
    depth_net, pose_net = DepthNet(encoder=config.model.encoder, ops=op_set), PoseNet(ops=op_set)
    x = jax.ShapeDtypeStruct((1, height, width, 3), jnp.float32)
    dv = init_variables(depth_net, seed, x, train=False)
    pv = init_variables(pose_net, seed + 1, x, x, train=False)
    if config.model.init_depth:
        dv = _load_init(config.model.init_depth, dv, "depthnet", DEPTH_ENCODER_MODELS, config.model.encoder)
    if config.model.init_pose:
        pv = _load_init(config.model.init_pose, pv, "posenet", ("posenet_encoder",))
    params = {"depth": dv["params"], "pose": pv["params"]}
    stats = {"depth": dv.get("batch_stats", {}), "pose": pv.get("batch_stats", {})}
    return depth_net, pose_net, params, stats


# Converted encoder-only checkpoints (tools/convert_checkpoint.py --model NAME) that can start a
# network's "encoder" sub-tree: an MPViT (ImageNet or MMSegmentation) for DepthNet, torchvision's
# ResNet18 for PoseNet.
DEPTH_ENCODER_MODELS = (*sorted(ENCODER_CONFIGS), "segnet_encoder")


def _load_init(path: str, fresh: PyTree, what: str, encoder_models: tuple[str, ...],
               encoder_name: str | None = None) -> PyTree:
    """Converted weights to start `what` from: the whole network, or its encoder alone (the
    paper's start from ImageNet), which replaces the fresh encoder and keeps the fresh decoder.
    DepthNet also starts from a SegNet's encoder (a teacher stage's best with the depth encoder's
    architecture): segmentation on the data's own labels, where no ImageNet weights exist."""
    loaded, meta = bj_checkpoint.load_variables(path)
    if what == "depthnet" and meta.get("model") == "segnet":
        if meta.get("encoder") != encoder_name:
            raise TrainingError(f"{path}: a SegNet with a {meta.get('encoder')} encoder, but model.encoder is "
                                f"{encoder_name!r}; only its encoder starts DepthNet, so they must match (train "
                                f"that teacher with --config.model.teacher_encoder={encoder_name})")
        loaded, meta = _segnet_encoder(loaded), {**meta, "model": encoder_name}
    if meta.get("model") not in encoder_models:
        return _check_matching(path, loaded, meta, fresh, what, f"--model {what}")
    encoder = {k: v["encoder"] for k, v in fresh.items()}
    encoder = _check_matching(path, loaded, meta, encoder, f"{what} encoder", f"--model {meta['model']}")
    return {k: {**v, "encoder": encoder[k]} for k, v in fresh.items()}


def _segnet_encoder(variables: PyTree) -> PyTree:
    """A SegNet's encoder sub-trees: {"params": params["encoder"], "batch_stats": ...}."""
    return {k: v["encoder"] for k, v in variables.items() if isinstance(v, dict) and "encoder" in v}


def _check_matching(path: str, loaded: PyTree, meta: dict, fresh: PyTree, what: str, convert_hint: str) -> PyTree:
    """`loaded` as jax arrays, once it has the tree and shapes of `fresh`."""
    if jax.tree_util.tree_structure(loaded) != jax.tree_util.tree_structure(fresh):
        raise TrainingError(f"{path}: variables do not match a {what} of this config "
                            f"(metadata {meta}); convert with tools/convert_checkpoint.py {convert_hint}")
    for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(fresh)):
        if np.shape(a) != np.shape(b):
            raise TrainingError(f"{path}: a {what} array has shape {np.shape(a)}, expected {np.shape(b)} "
                                f"(metadata {meta})")
    return jax.tree_util.tree_map(jnp.asarray, loaded)


def make_optimizer(lr: float, config) -> optax.GradientTransformation:
    """Adam whose learning rate is a value in the optimizer state, not a constant of the compiled
    step: runs that differ only in their learning rate share one persistent-cache entry."""
    return optax.inject_hyperparams(optax.adam, static_args=("b1", "b2"))(
        learning_rate=lr, b1=config.optim.b1, b2=config.optim.b2)


def with_learning_rate(opt_state: PyTree, lr: float) -> PyTree:
    """`opt_state` (from `make_optimizer`) with its learning rate set to `lr`: a resumed run uses
    the learning rate it is given, not the one stored in its checkpoint."""
    hyper = dict(opt_state.hyperparams)
    hyper["learning_rate"] = jnp.asarray(lr, jnp.asarray(hyper["learning_rate"]).dtype)
    return opt_state._replace(hyperparams=hyper)


# --------------------------------------------------------------------------------------------
# logging

class Logger:
    """metrics.jsonl + TensorBoard, written by process 0 only."""

    def __init__(self, workdir: pathlib.Path):
        self.active = jax.process_index() == 0
        self.path = workdir / "metrics.jsonl"
        self._tb = None
        if self.active:
            from tensorboardX import SummaryWriter
            self._tb = SummaryWriter(str(workdir / "tb"))

    def scalars(self, stage: str, step: int, values: dict, kind: str = "train") -> None:
        if not self.active:
            return
        record = {"stage": stage, "kind": kind, "step": int(step), "time": time.time(),
                  **{k: float(v) for k, v in values.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        for k, v in values.items():
            self._tb.add_scalar(f"{stage}/{kind}/{k}", float(v), int(step))

    def images(self, stage: str, step: int, depths: np.ndarray) -> None:
        if not self.active:
            return
        from borejax.viz import colorize
        for i, d in enumerate(depths):
            self._tb.add_image(f"{stage}/val_depth/{i}", colorize(d, invert=True), int(step), dataformats="HWC")

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


# One colour per stage in both panels (matplotlib's default cycle would give stage 1 a
# different colour on the left, where the teacher's loss comes first, than on the right).
STAGE_COLORS = {"teacher": "tab:blue", "stage1": "tab:orange", "stage2": "tab:green"}


def curves_figure(records: list[dict]):
    """The learning-curves figure of `metrics.jsonl` records: train loss and validation AbsRel
    (or, with photometric validation, the validation photometric loss)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    key = "abs_rel" if any("abs_rel" in r for r in records if r["kind"] == "val") else "photo"
    # Stage 2 continues stage 1: draw it after stage 1's last step.
    stage1_steps = [r["step"] for r in records if r["stage"] == "stage1"]
    offset = {"teacher": 0, "stage1": 0, "stage2": (max(stage1_steps) + 1) if stage1_steps else 0}
    for stage in STAGES:
        tr = [r for r in records if r["stage"] == stage and r["kind"] == "train"]
        va = [r for r in records if r["stage"] == stage and r["kind"] == "val" and key in r]
        color = STAGE_COLORS[stage]
        if tr:
            axes[0].plot([r["step"] + offset[stage] for r in tr], [r["loss"] for r in tr], color=color, label=stage)
        if va:
            axes[1].plot([r["step"] + offset[stage] for r in va], [r[key] for r in va], "o-", color=color,
                         label=stage)
        for kind, ls, label in (("val_untrained", "--", "untrained"), ("val_constant", ":", "constant prediction")):
            ref = [r for r in records if r["stage"] == stage and r["kind"] == kind]
            if ref and key in ref[-1]:
                axes[1].axhline(ref[-1][key], color="gray", ls=ls, label=label)
    axes[0].set(title="training loss", xlabel="step (stage 2 after stage 1)", yscale="log")
    title = "validation AbsRel (median-scaled)" if key == "abs_rel" else "validation photometric loss"
    axes[1].set(title=title, xlabel="step (stage 2 after stage 1)")
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend()
    fig.tight_layout()
    return fig


def plot_curves(workdir: pathlib.Path) -> pathlib.Path | None:
    """Learning curves (train loss, validation AbsRel) of every stage as `workdir/curves.png`."""
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return None
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    fig = curves_figure(records)
    import matplotlib.pyplot as plt

    out = workdir / "curves.png"
    tmp = out.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, out)
    return out


# --------------------------------------------------------------------------------------------
# validation

def validate(depth_net: DepthNet, variables: PyTree, root: pathlib.Path, config,
             baseline: bool = False) -> tuple[dict, np.ndarray]:
    """Depth metrics (median-scaled) and DBE on the validation scenes, through the same
    `borejax.evaluate.evaluate_depth` as `python -m borejax.evaluate`; also returns the depth of
    the first `num_val_images` frames for TensorBoard. With `baseline`, the values also hold
    `constant`: a constant prediction's metrics on the same frames."""
    from borejax.data import pipeline
    from borejax.evaluate import evaluate_depth
    from borejax.infer import depth_forward

    def batches():
        return pipeline.eval_batches(root, "val", height=config.data.height, width=config.data.width,
                                     batch_size=config.data.val_batch_size)

    result = evaluate_depth(variables, depth_net, batches(), config.data.val_protocol,
                            max_batches=config.data.val_max_batches or None, baseline=baseline)
    if not result.get("num_images"):
        raise TrainingError(f"{root}: the validation split has no images (check training/val.txt)")
    first = next(batches())
    shown = np.asarray(depth_forward()(depth_net, variables, np.asarray(first["img"], np.float32)))
    values = {k: float(v) for k, v in result.items() if isinstance(v, (int, float))}
    if baseline:
        values["constant"] = result["constant"]
    return values, shown[: config.data.num_val_images, ..., 0]


# What each data.val_mode selects the best epoch by (lower is better in both).
VAL_METRICS = {"depth": "abs_rel", "photo": "photo"}
METRIC_NAMES = {"abs_rel": "AbsRel", "photo": "photometric loss"}


def photo_val_loader(root: pathlib.Path, config):
    """The validation scenes' frame windows for `validate_photo` (no pseudo depth needed)."""
    from borejax.data import pipeline

    return pipeline.TrainLoader(root, split="val", height=config.data.height, width=config.data.width,
                                batch_size=1, seed=config.seed, frame_k=config.data.frame_k,
                                num_refs=config.data.num_refs, pseudo_dir=None, augment=False, num_workers=0)


def validate_photo(eval_fn, variables: PyTree, loader, config) -> tuple[dict, np.ndarray]:
    """SC-Depth's photometric validation, for data without GT depth: the mean L_view of both
    networks (eval mode) over the validation scenes' frame windows (`photo_val_loader`),
    unaugmented, in file order. `eval_fn` is the jitted `steps.make_photo_eval` function;
    `variables` holds host copies of {"params", "batch_stats"} of both networks. Only whole
    batches are scored (one compile)."""
    b = min(config.data.val_batch_size, loader.num_samples)
    n_batches = loader.num_samples // b
    if config.data.val_max_batches:
        n_batches = min(n_batches, config.data.val_max_batches)
    total, shown = 0.0, None
    for i in range(n_batches):
        photo, depth = eval_fn(variables["params"], variables["batch_stats"],
                               loader.unaugmented_batch(range(i * b, (i + 1) * b)))
        total += float(photo)
        if shown is None:
            shown = np.asarray(depth)[: config.data.num_val_images, ..., 0]
    return {"photo": total / n_batches, "num_images": float(n_batches * b)}, shown


@functools.lru_cache(maxsize=4)
def _photo_eval_fn(depth_net: DepthNet, pose_net: PoseNet, weights: losses.LossWeights):
    # One jitted function for both depth stages: stage 2 reuses stage 1's compiled program.
    return jax.jit(steps.make_photo_eval(depth_net, pose_net, weights))


def make_validator(config, root: pathlib.Path, depth_net: DepthNet, pose_net: PoseNet):
    """validator(state, baseline=False) -> (values, shown depth) for config.data.val_mode: depth
    metrics against the validation GT ("depth") or the photometric loss ("photo")."""
    if config.data.val_mode == "photo":
        eval_fn = _photo_eval_fn(depth_net, pose_net, loss_weights(config, "stage1"))
        loader = photo_val_loader(root, config)  # once per stage: the scene lists and K files

        def validator(state, baseline: bool = False):
            del baseline  # a constant prediction needs GT depth
            variables = to_host({"params": state.params, "batch_stats": state.batch_stats})
            return validate_photo(eval_fn, variables, loader, config)
    else:
        def validator(state, baseline: bool = False):
            variables = to_host({"params": state.params["depth"], "batch_stats": state.batch_stats["depth"]})
            return validate(depth_net, variables, root, config, baseline=baseline)
    return validator


def check_dataset(config, root: pathlib.Path, stages: tuple[str, ...], workdir: pathlib.Path) -> None:
    """Before anything trains: the folders the run's stages need, with what to do without them
    (data from a video has neither segmentation labels nor GT depth)."""
    from borejax.data import folders

    if "teacher" in stages and not (workdir / "teacher" / "done.json").exists():
        for name in folders.read_scene_list(root, "train"):
            if not (root / "training" / name / folders.LABEL_DIR).is_dir():
                raise TrainingError(
                    f"{root / 'training' / name / folders.LABEL_DIR}: no segmentation labels, which the teacher "
                    f"stage trains on. Without labels, give a trained teacher "
                    f"(--config.model.teacher_checkpoint=DIR, e.g. the official MPViT-tiny UperNet converted "
                    f"with tools/convert_checkpoint.py --model segnet_encoder) or train stage 1 only "
                    f"(--config.stage=stage1, no L_sem)")
    if config.data.val_mode == "depth" and any(s != "teacher" for s in stages):
        for name in folders.read_scene_list(root, "val"):
            if not (root / "training" / name / folders.DEPTH_DIR).is_dir():
                raise TrainingError(
                    f"{root / 'training' / name / folders.DEPTH_DIR}: no GT depth for validation "
                    f"(data.val_mode='depth'). Without GT depth, select the best epoch by the photometric "
                    f"loss on the validation scenes: --config.data.val_mode=photo")


def format_row(stage: str, epoch: int, values: dict) -> str:
    keys = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "dbe_acc", "dbe_comp"]
    if "abs_rel" not in values:  # photometric validation
        keys = ["photo"]
    head = " ".join(f"{k:>9}" for k in keys)
    vals = " ".join(f"{values[k]:9.4f}" if k in values else f"{'-':>9}" for k in keys)
    return f"[{stage} epoch {epoch}] validation\n  {head}\n  {vals}"


# --------------------------------------------------------------------------------------------
# one stage

def run_stage(stage: str, config, workdir: pathlib.Path, root: pathlib.Path, mesh, logger: Logger,
              init: dict) -> dict:
    """Trains one stage to its end (resuming from its latest checkpoint) and returns its summary.

    `init` carries what the stage starts from: for stage 2 the best stage-1 variables and the
    teacher variables.
    """
    from borejax.data import pipeline

    stage_dir = workdir / stage
    done_file = stage_dir / "done.json"
    if done_file.exists():
        summary = json.loads(done_file.read_text())
        print(f"[{stage}] already finished (best {summary.get('best_metric')}); skipping", flush=True)
        return summary
    stage_dir.mkdir(parents=True, exist_ok=True)
    scfg = config[stage]
    height, width = config.data.height, config.data.width
    n_proc, pid = jax.process_count(), jax.process_index()
    if config.batch_size % (mesh.size) != 0:
        raise TrainingError(f"config.batch_size={config.batch_size} is not divisible by the {mesh.size} devices")
    loader = pipeline.TrainLoader(
        root, height=height, width=width, batch_size=config.batch_size, seed=config.seed,
        frame_k=config.data.frame_k, num_refs=config.data.num_refs, pseudo_dir=config.data.pseudo_dir,
        with_labels=(stage == "teacher"), augment=config.data.augment, num_workers=config.data.num_workers,
        shard_index=pid, shard_count=n_proc)
    steps_per_epoch = scfg.steps_per_epoch or loader.steps_per_epoch
    total_steps = scfg.epochs * steps_per_epoch
    rng = jax.random.fold_in(jax.random.PRNGKey(config.seed), STAGES.index(stage))
    tx = make_optimizer(scfg.lr, config)

    teacher_vars = None
    if stage == "teacher":
        seg_net = SegNet(num_classes=config.model.num_classes, encoder=config.model.teacher_encoder,
                         ops=ops.for_backend(getattr(config.model, "fast_cpu_ops", True)))
        v = init_variables(seg_net, config.seed, jax.ShapeDtypeStruct((1, height, width, 3), jnp.float32), train=False)
        state = steps.TrainState.create(v["params"], v.get("batch_stats", {}), tx)
        step_fn = steps.make_teacher_step(seg_net)
        depth_net = None
    else:
        depth_net, pose_net, params, stats = init_depth_pose(config, config.seed + 10, height, width)
        if stage == "stage2":
            if init["depth_pose"] is not None:  # None: start from model.init_depth/init_pose, loaded above
                params, stats = init["depth_pose"]
            teacher_vars = init["teacher_vars"]
        state = steps.TrainState.create(params, stats, tx)
        teacher = SegNet(num_classes=config.model.num_classes, encoder=config.model.teacher_encoder,
                         ops=ops.for_backend(getattr(config.model, "fast_cpu_ops", True))) \
            if stage == "stage2" else None
        step_fn = steps.make_depth_step(depth_net, pose_net, loss_weights(config, stage), teacher)

    sharded = ShardedStep(step_fn, mesh)
    metric = VAL_METRICS[config.data.val_mode]
    validator = make_validator(config, root, depth_net, pose_net) if depth_net is not None else None
    # Synchronous saves: the loop waits for each one anyway, so a checkpoint is complete on disk
    # before the next step runs. With asynchronous ones orbax counted that wait as "waiting for
    # previous save" and logged a warning into the progress bar at the next save.
    mngr = ocp.CheckpointManager(
        (stage_dir / "checkpoints").resolve(),
        options=ocp.CheckpointManagerOptions(max_to_keep=1, create=True, enable_async_checkpointing=False))
    meta = {"epoch": 0, "best_metric": None, "best_epoch": None, "metric": metric}
    start = 0
    if mngr.latest_step() is not None:
        start = mngr.latest_step()
        restored = mngr.restore(start, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(_abstract(state)), meta=ocp.args.JsonRestore()))
        state = state.replace(**{k: getattr(restored.state, k) for k in
                                 ("step", "params", "batch_stats", "opt_state")})
        state = state.replace(opt_state=with_learning_rate(state.opt_state, scfg.lr))
        meta = dict(restored.meta)
        if meta.get("metric", "abs_rel") != metric:  # its best so far is another quantity
            modes = {v: k for k, v in VAL_METRICS.items()}
            raise TrainingError(f"[{stage}] {stage_dir / 'checkpoints'} was validated with data.val_mode="
                                f"{modes.get(meta.get('metric', 'abs_rel'))!r}: resume with that "
                                f"--config.data.val_mode, or start a new workdir")
        print(f"[{stage}] resumed from step {start} of {total_steps} ({stage_dir / 'checkpoints'})", flush=True)
    state = sharded.put_replicated(state)
    if teacher_vars is not None:
        teacher_vars = sharded.put_replicated(teacher_vars)

    def save(step: int) -> None:
        mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                meta=ocp.args.JsonSave(meta)), force=True)
        mngr.wait_until_finished()

    if stage == "stage1" and start == 0 and pid == 0:
        # The references that "it learns" is measured against: the untrained network, and a
        # constant prediction (the GT median everywhere, after median scaling).
        val, _ = validator(state, baseline=True)
        const = val.pop("constant", None)  # photometric validation has none
        logger.scalars(stage, 0, val, kind="val_untrained")
        meta["untrained_val"], meta["constant_val"] = val, const
        print(format_row(stage, 0, val).replace("validation", "validation (untrained)"), flush=True)
        if const is not None:
            logger.scalars(stage, 0, const, kind="val_constant")
            print(format_row(stage, 0, const).replace("validation", "validation (constant prediction)"), flush=True)

    bar = tqdm(total=total_steps, initial=start, desc=stage, disable=pid != 0, dynamic_ncols=True,
               file=sys.stdout)
    t0 = time.time()
    batches = loader.iterate(start)
    try:
        for step in range(start, total_steps):
            batch = sharded.put_batch(next(batches))
            state, m = sharded(state, batch, jax.random.fold_in(rng, step), teacher_vars)
            m = {k: float(v) for k, v in to_host(m).items()}
            if not (math.isfinite(m["loss"]) and math.isfinite(m["grad_norm"])):
                raise TrainingError(
                    f"[{stage}] non-finite loss or gradient at step {step} ({m}); stopped. The last good "
                    f"checkpoint is kept in {stage_dir / 'checkpoints'} (step {mngr.latest_step()}).")
            bar.update(1)
            bar.set_postfix(loss=f"{m['loss']:.4f}")
            if step % config.log_every == 0 or step == total_steps - 1:
                logger.scalars(stage, step, m)
            epoch_end = (step + 1) % steps_per_epoch == 0
            if epoch_end:
                meta["epoch"] = (step + 1) // steps_per_epoch
                if depth_net is not None and pid == 0:
                    # Validation runs on process 0 from host copies, outside the sharded mesh.
                    val, shown = validator(state)
                    logger.scalars(stage, step, val, kind="val")
                    logger.images(stage, step, shown)
                    tqdm.write(format_row(stage, meta["epoch"], val), file=sys.stdout)
                    if meta["best_metric"] is None or val[metric] < meta["best_metric"]:
                        meta["best_metric"], meta["best_epoch"] = float(val[metric]), meta["epoch"]
                        meta["best_val"] = val
                        _save_best(stage_dir, state, config, stage)
            if epoch_end or (step + 1) % config.checkpoint_every == 0:
                save(step + 1)
    finally:
        bar.close()
        if hasattr(batches, "close"):
            batches.close()
    if stage == "teacher" or meta["best_metric"] is None:
        _save_best(stage_dir, state, config, stage)
    elapsed = time.time() - t0
    summary = {"stage": stage, "steps": total_steps, "best_metric": meta["best_metric"],
               "best_metric_name": metric if stage != "teacher" else None,
               "best_epoch": meta["best_epoch"], "best_val": meta.get("best_val"),
               "untrained_val": meta.get("untrained_val"), "constant_val": meta.get("constant_val"),
               "seconds_this_run": elapsed, "compiles": sharded.cache_size()}
    mngr.close()
    if pid == 0:
        from borejax.data.io import write_json  # cv2 behind it: not at import time

        write_json(done_file, summary)
    return summary


def _abstract(tree: PyTree) -> PyTree:
    return jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, tree)


def _save_best(stage_dir: pathlib.Path, state, config, stage: str) -> None:
    if jax.process_index() != 0:
        return
    host = to_host({"params": state.params, "batch_stats": state.batch_stats})
    if stage == "teacher":
        bj_checkpoint.save_variables(stage_dir / "best", host,
                                     {"model": "segnet", "encoder": config.model.teacher_encoder,
                                      "num_classes": config.model.num_classes})
        return
    for name, key in (("depthnet", "depth"), ("posenet", "pose")):
        meta = {"model": name, "height": config.data.height, "width": config.data.width, "stage": stage}
        if name == "depthnet":
            meta["encoder"] = config.model.encoder
        bj_checkpoint.save_variables(stage_dir / "best" / name,
                                     {"params": host["params"][key], "batch_stats": host["batch_stats"][key]},
                                     meta)


def _load_best_depth_pose(stage_dir: pathlib.Path):
    dv, _ = bj_checkpoint.load_variables(stage_dir / "best" / "depthnet")
    pv, _ = bj_checkpoint.load_variables(stage_dir / "best" / "posenet")
    params = {"depth": dv["params"], "pose": pv["params"]}
    stats = {"depth": dv.get("batch_stats", {}), "pose": pv.get("batch_stats", {})}
    return params, stats


# --------------------------------------------------------------------------------------------
# entry points

def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> dict:
    """Runs the configured stages in `workdir` (resuming) and returns a summary per stage."""
    workdir = pathlib.Path(workdir).expanduser().resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    stages = STAGES if config.stage == "all" else (config.stage,)
    for s in stages:
        if s not in STAGES:
            raise TrainingError(f"--config.stage={config.stage!r}: expected 'all' or one of {STAGES}")
    if config.data.val_mode not in VAL_METRICS:
        raise TrainingError(f"--config.data.val_mode={config.data.val_mode!r}: expected one of {sorted(VAL_METRICS)}")
    if config.stage == "all" and config.model.teacher_checkpoint:
        stages = tuple(s for s in stages if s != "teacher")  # the given teacher replaces that stage
    if jax.process_index() == 0:
        (workdir / "config.json").write_text(config.to_json_best_effort(indent=2))
    root = dataset_root(config)
    print(f"dataset: {root}", flush=True)
    check_dataset(config, root, stages, workdir)
    given_teacher = None
    if config.model.teacher_checkpoint and "stage2" in stages:
        given_teacher = _teacher_vars(config, workdir)  # a wrong one fails here, not after stage 1
        print(f"teacher: not trained; stage 2 uses {config.model.teacher_checkpoint}", flush=True)
    if (config.model.init_depth or config.model.init_pose) and any(
            s in stages and not (workdir / s / "done.json").exists() for s in ("stage1", "stage2")):
        # Loaded again by the depth stage; a wrong one fails here, not after the teacher stage.
        init_depth_pose(config, config.seed + 10, config.data.height, config.data.width)
    mesh = make_mesh()
    logger = Logger(workdir)
    results: dict[str, dict] = {}
    try:
        init: dict = {}
        for s in stages:
            if s == "stage2" and not (workdir / s / "done.json").exists():
                init["depth_pose"] = _stage2_start(config, workdir)
                init["teacher_vars"] = given_teacher if given_teacher is not None else _teacher_vars(config, workdir)
            results[s] = run_stage(s, config, workdir, root, mesh, logger, init)
    finally:
        logger.close()
    last_depth = exported_stage(results)
    if last_depth and jax.process_index() == 0:
        _export_final(workdir / last_depth / "best", workdir / "export")
        plot_curves(workdir)
    return results


def exported_stage(results: dict) -> str | None:
    """The stage whose best weights go to workdir/export: the last depth stage that ran."""
    return next((s for s in ("stage2", "stage1") if s in results), None)


def _stage2_start(config, workdir: pathlib.Path):
    """Stage 2's starting (params, stats): the best stage-1 weights, or None when there are none
    and model.init_depth/init_pose are set (run_stage's init_depth_pose has loaded those)."""
    best = workdir / "stage1" / "best"
    if not (best / "depthnet").exists():
        if config.model.init_depth and config.model.init_pose:
            return None
        raise TrainingError(f"stage2 starts from the best stage-1 weights, but {best} does not exist: run "
                            f"--config.stage=stage1 first (same workdir) or set model.init_depth/init_pose")
    return _load_best_depth_pose(workdir / "stage1")


def _teacher_vars(config, workdir: pathlib.Path) -> PyTree:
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
    encoder_name = config.model.teacher_encoder
    fresh = jax.eval_shape(lambda: MPViT(encoder_config(encoder_name)).init(
        jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3)), train=False))
    if meta.get("model") in DEPTH_ENCODER_MODELS:
        encoder = loaded
    elif meta.get("model") == "segnet":
        encoder = _segnet_encoder(loaded)
    else:
        raise TrainingError(f"{path}: holds a {meta.get('model')!r} model, expected a teacher: 'segnet' (the "
                            f"teacher stage's) or an encoder ('segnet_encoder', tools/convert_checkpoint.py)")
    if meta.get("encoder") and meta["encoder"] != encoder_name:
        raise TrainingError(f"{path}: a {meta['encoder']} teacher, but model.teacher_encoder is {encoder_name!r}: "
                            f"set --config.model.teacher_encoder={meta['encoder']}")
    encoder = _check_matching(str(path), encoder, meta, fresh, f"{encoder_name} teacher encoder",
                              "--model segnet_encoder")
    return {k: {"encoder": v} for k, v in encoder.items()}


def _export_final(best: pathlib.Path, export: pathlib.Path) -> None:
    """Copies the final best weights to workdir/export for infer / evaluate / export_onnx."""
    import shutil
    tmp = export.with_name(export.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(best, tmp)
    shutil.rmtree(export, ignore_errors=True)
    os.replace(tmp, export)


def _split_config_arg(argv: list[str]) -> tuple[str, list[str]]:
    """(the --config file named in argv, or the default; argv without it). absl's `--config X`
    and `--config=X` forms; the --config.FIELD overrides stay."""
    path, rest, skip = str(DEFAULT_CONFIG), [], False
    for i, a in enumerate(argv):
        if skip:
            skip = False
        elif a in ("--config", "-config") and i + 1 < len(argv):
            path, skip = argv[i + 1], True
        elif a.startswith(("--config=", "-config=")):
            path = a.split("=", 1)[1]
        else:
            rest.append(a)
    return path, rest


def shipped_configs() -> dict[str, pathlib.Path]:
    """borejax's own configs by name ("default", "smoke", ...): the repository's configs/, which
    installs as the package borejax.configs."""
    import importlib.resources

    folder = importlib.resources.files("borejax.configs")
    return {f.name[:-3]: pathlib.Path(str(f)) for f in folder.iterdir()
            if f.name.endswith(".py") and not f.name.startswith("_")}


def config_path(arg: str) -> pathlib.Path:
    """The file that `--config ARG` names: a file that exists, else a shipped config by name
    (`smoke`, `smoke.py`, or `configs/smoke.py` run from outside the checkout)."""
    file = pathlib.Path(arg).expanduser()
    if file.is_file():
        return file
    shipped = shipped_configs()
    name = file.name[:-3] if file.name.endswith(".py") else file.name
    if name in shipped and (file.parent == pathlib.Path(".") or file.parent.name == "configs"):
        return shipped[name]
    raise TrainingError(f"--config {arg}: no such file, and not one of borejax's configs "
                        f"({', '.join(sorted(shipped))}, in {next(iter(shipped.values())).parent})")


def load_config_file(path: str) -> ml_collections.ConfigDict:
    """`get_config()` of a config file or shipped config (`config_path`); TrainingError naming it
    when it is missing or broken."""
    import importlib.util

    file = config_path(path)
    spec = importlib.util.spec_from_file_location(f"borejax_config_{file.stem}", file)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
        return module.get_config()
    except Exception as exc:  # a user's file: any error in it is theirs to see, named
        raise TrainingError(f"--config {path}: cannot load it ({type(exc).__name__}: {exc})") from None


def config_fields(config: ml_collections.ConfigDict, prefix: str = "") -> list[tuple[str, Any]]:
    """(dotted field name, value) of every leaf of a config, in ConfigDict order (sorted by name)."""
    out = []
    for key, value in config.items():
        if isinstance(value, ml_collections.ConfigDict):
            out.extend(config_fields(value, f"{prefix}{key}."))
        else:
            out.append((prefix + key, value))
    return out


def _check_overrides(argv: list[str], config: ml_collections.ConfigDict, path: str) -> None:
    """Every --config.FIELD names a field of the config (ml_collections would raise a bare
    AttributeError deep inside its flag parser)."""
    import difflib

    names = [name for name, _ in config_fields(config)]
    # a group may be set as a whole (`--config.stage1='{...}'`): every dotted prefix is a field too
    groups = {".".join(parts[:i]) for parts in (n.split(".") for n in names) for i in range(1, len(parts))}
    for a in argv:
        if not a.startswith("--config."):
            continue
        field = a[len("--config."):].split("=", 1)[0]
        if field in names or field in groups:
            continue
        near = difflib.get_close_matches(field, names, n=3, cutoff=0.6)
        hint = f"; did you mean {' or '.join(near)}?" if near else "; `--help` lists the fields"
        raise TrainingError(f"{a}: {path} has no field {field!r}{hint}")


def main(argv=None) -> int:
    from absl import flags
    from ml_collections import config_flags

    from borejax.data import check_not_starting_worker

    check_not_starting_worker("borejax.train.main")  # in a data-loader worker: stop before any work
    argv = sys.argv if argv is None else [sys.argv[0]] + list(argv)
    flags_ = flags.FlagValues()
    path, rest = _split_config_arg(argv[1:])
    argv = argv[:1] + rest
    try:
        path = str(config_path(path))  # messages name the file
        config = load_config_file(path)
        if any(a in ("-h", "--help", "--helpfull") for a in argv[1:]):
            print(__doc__)
            print("Flags:")
            print(f"  --config FILE|NAME  training config: a file, or one of borejax's by name "
                  f"({', '.join(sorted(shipped_configs()))}; default {DEFAULT_CONFIG})")
            print(f"  --workdir DIR     checkpoints, logs and exports (default {DEFAULT_WORKDIR})")
            print("  --config.FIELD=VALUE   override one config field")
            print(f"\nConfig fields of {path} (values as that file sets them):")
            for name, value in config_fields(config):
                print(f"  {name} = {value!r}")
            return 0
        _check_overrides(argv[1:], config, path)
        # ml_collections finds the --config.FIELD overrides by scanning the argv it is given here.
        config_flags.DEFINE_config_dict("config", config, "Training config.", flag_values=flags_,
                                        lock_config=True, sys_argv=argv)
        flags.DEFINE_string("workdir", DEFAULT_WORKDIR, "Where checkpoints, logs and exports go.", flag_values=flags_)
        flags_(argv)
    except (flags.Error, TrainingError) as exc:  # each message names the flag or file
        print(f"error: {exc}", file=sys.stderr)
        return 2
    runtime.enable_compilation_cache()
    maybe_initialize_distributed()
    try:
        results = train_and_evaluate(flags_.config, flags_.workdir)
    except (TrainingError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for line in summary_lines(results, pathlib.Path(flags_.workdir).expanduser().resolve()):
        print(line)
    return 0


def summary_lines(results: dict, workdir: pathlib.Path) -> list[str]:
    """The end-of-run summary: each stage's best validation AbsRel (or photometric loss), and
    which weights export/ holds. Stage 2 can end worse than the stage-1 weights it started from (its one short epoch
    on the synthetic default); the export still holds stage 2's best, as the paper's final
    model is, so the summary says where the better stage-1 weights are."""
    lines = []
    for stage, r in results.items():
        if stage == "teacher":
            lines.append(f"teacher: {r.get('steps')} steps (segmentation; no depth validation)")
            continue
        best, metric = r.get("best_metric"), r.get("best_metric_name") or "abs_rel"
        if best is None:
            lines.append(f"{stage}: {r.get('steps')} steps, no validation {METRIC_NAMES[metric]}")
            continue
        line = f"{stage}: best validation {METRIC_NAMES[metric]} {best:.4f} (epoch {r.get('best_epoch')})"
        for key, what in (("untrained_val", "untrained"), ("constant_val", "constant prediction")):
            ref = (r.get(key) or {}).get(metric)
            if ref is not None:
                line += f"; {what} {ref:.4f}"
        lines.append(line)
    last = exported_stage(results)
    if last:
        lines.append(f"export: {workdir / 'export'} holds {last}/best")
        s1, s2 = (results.get(s, {}).get("best_metric") for s in ("stage1", "stage2"))
        if last == "stage2" and s1 is not None and s2 is not None and s1 < s2:
            lines.append(f"note: stage 1's best ({s1:.4f}) beat stage 2's ({s2:.4f}) on validation; "
                         f"its weights are in {workdir / 'stage1' / 'best'}")
    return lines


if __name__ == "__main__":
    sys.exit(main())
