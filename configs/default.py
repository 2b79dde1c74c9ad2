"""Default: all three stages on the built-in synthetic video dataset, sized for a 2-core CPU.

    python -m borejax.train                      # same as --config configs/default.py

Renders the synthetic dataset on first use, then trains the semantic teacher, stage 1 and stage 2
at 96x128, batch 4, in minutes on 2 CPU cores, and exports the best weights to WORKDIR/export.
It reaches a validation AbsRel below the untrained network's and a constant prediction's on the
held-out synthetic rooms; the measured figures and times are in BENCHMARKS.md ("Default run").

Every default of every config lives here, one line each; the other configs import this one and
change what differs. A config of your own does the same:

    from borejax.configs import default

    def get_config():
        c = default.get_config()
        c.batch_size = 8
        return c
"""

import dataclasses

import ml_collections

from borejax.data import synthetic
from borejax.losses.weights import LossWeights


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0  # initialisation, data order and augmentation
    c.stage = "all"  # "all" (teacher, stage1, stage2) or one of them
    c.batch_size = 4  # global batch, split over all devices
    c.log_every = 10  # steps between metrics.jsonl / TensorBoard records
    c.checkpoint_every = 100  # steps between orbax checkpoints (every epoch end is one too)

    c.data = ml_collections.ConfigDict()
    c.data.kind = "synthetic"  # "synthetic": the built-in set, rendered on first use; "folder": an SC-Depth layout
    c.data.root = ""  # the SC-Depth layout's root ("folder"); for "synthetic" a cache-folder override
    c.data.height = 96  # network input height (a multiple of 32)
    c.data.width = 128  # network input width (a multiple of 32)
    c.data.frame_k = 1  # references are the frames t-k and t+k
    c.data.num_refs = 2  # reference frames per sample
    # The synthetic set's sizes (SyntheticConfig's fields): the built-in set's, whose cache sits at
    # the plain path; other sizes are cached beside it.
    c.data.synthetic = ml_collections.ConfigDict({k: getattr(synthetic.BUILTIN, k) for k in (
        "scenes", "val_scenes", "test_scenes", "frames", "test_frames", "height", "width", "seed")})
    c.data.pseudo_dir = "pseudo_depth"  # the pseudo-depth folder inside each scene
    c.data.augment = True  # random flip and scale-crop (K updated)
    c.data.num_workers = 2  # data-loader processes (0: in the training process)
    c.data.val_mode = "depth"  # best epoch by "depth" (AbsRel vs GT) or "photo" (L_view; data without GT)
    c.data.val_protocol = "synthetic"  # borejax.metrics protocol: "nyu", "kitti" or "synthetic"
    c.data.val_max_batches = 0  # validation batches per epoch (0: every validation image)
    c.data.val_batch_size = 4  # validation batch size
    c.data.num_val_images = 4  # colour-mapped validation depths per epoch in TensorBoard

    c.model = ml_collections.ConfigDict()
    c.model.encoder = "mpvit_tiny"  # DepthNet's MPViT size
    c.model.teacher_encoder = "mpvit_tiny_mlp4"  # the semantic teacher's MPViT (the official one: MLP ratio 4)
    c.model.num_classes = 7  # segmentation classes of the teacher's labels (synthetic: 7)
    # The shifted-sum / matmul CPU kernels on the CPU backend; off = plain lax convs, what GPUs and
    # the ONNX export use.
    c.model.fast_cpu_ops = True
    # Converted checkpoints (tools/convert_checkpoint.py) to start from: a whole network or its
    # encoder alone (an ImageNet MPViT, torchvision's ResNet18), or for init_depth a SegNet whose
    # encoder is model.encoder (a teacher stage run with teacher_encoder=model.encoder).
    c.model.init_depth = ""  # DepthNet, MPViT encoder or SegNet to start stage 1 from ("": random)
    c.model.init_pose = ""  # PoseNet or ResNet18 encoder to start stage 1 from ("": random)
    c.model.teacher_checkpoint = ""  # a trained teacher (SegNet or its encoder); skips the teacher stage

    c.optim = ml_collections.ConfigDict()
    c.optim.b1 = 0.9  # Adam β1 (each stage's learning rate is in its own group below)
    c.optim.b2 = 0.999  # Adam β2

    # Every weight and switch of the loss: borejax.losses.LossWeights' fields and defaults (its
    # comments say what each is), so each is settable as --config.loss.FIELD=VALUE.
    c.loss = ml_collections.ConfigDict(
        {k: ml_collections.config_dict.placeholder(int) if v is None else v
         for k, v in dataclasses.asdict(LossWeights()).items()})

    # Per stage: epochs, steps per epoch (0: one pass over the training samples), learning rate.
    # Sized for the 2-core default run; lr 2e-4 in stage 1 instead of the paper's 1e-4 for that
    # short schedule (BENCHMARKS.md).
    c.teacher = ml_collections.ConfigDict(dict(epochs=1, steps_per_epoch=60, lr=3e-4))
    c.stage1 = ml_collections.ConfigDict(dict(epochs=2, steps_per_epoch=85, lr=2e-4))
    c.stage2 = ml_collections.ConfigDict(dict(epochs=1, steps_per_epoch=50, lr=1e-4))
    return c
