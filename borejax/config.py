"""Shared defaults for every training config in configs/ (not a config to run on its own).

Each runnable config imports `base_config()` and overrides what differs.
"""

import ml_collections

from borejax.data import synthetic


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    # teacher -> stage1 -> stage2 when "all"; otherwise one of them.
    c.stage = "all"

    c.data = ml_collections.ConfigDict()
    # "synthetic" generates the built-in dataset on first use; "folder" reads an SC-Depth layout.
    c.data.kind = "synthetic"
    c.data.root = ""  # SC-Depth layout root for kind="folder"; synthetic: cache dir override
    c.data.height = 96
    c.data.width = 128
    c.data.frame_k = 1
    c.data.num_refs = 2
    # Sizes of the synthetic dataset (borejax.data.synthetic.SyntheticConfig fields), the built-in
    # set's by default; a non-default set is cached beside the built-in one.
    c.data.synthetic = ml_collections.ConfigDict({k: getattr(synthetic.BUILTIN, k) for k in (
        "scenes", "val_scenes", "test_scenes", "frames", "test_frames", "height", "width", "seed")})
    c.data.pseudo_dir = "pseudo_depth"
    c.data.augment = True
    c.data.num_workers = 2
    # How the best epoch is chosen: "depth", validation AbsRel against the validation scenes'
    # GT depth; "photo", the photometric loss on the validation scenes' frames (SC-Depth's
    # choice for data without GT depth, e.g. your own video).
    c.data.val_mode = "depth"
    # Validation protocol for borejax.metrics.depth_errors: "nyu", "kitti" or "synthetic".
    c.data.val_protocol = "synthetic"
    c.data.val_max_batches = 0  # 0 = every validation image
    c.data.val_batch_size = 4
    c.data.num_val_images = 4  # colour-mapped depth images per epoch in TensorBoard

    c.model = ml_collections.ConfigDict()
    c.model.encoder = "mpvit_tiny"
    c.model.teacher_encoder = "mpvit_tiny_mlp4"
    c.model.num_classes = 7  # segmentation classes of the teacher's labels (synthetic: 7)
    # Optional converted checkpoints (tools/convert_checkpoint.py output directories).
    # A whole network, or an encoder alone (the decoder then starts from random weights): an
    # ImageNet MPViT (--model mpvit_tiny) for init_depth, torchvision's ResNet18 (--model
    # posenet_encoder) for init_pose, as the paper starts. init_depth also takes a SegNet whose
    # encoder is model.encoder (a teacher stage run with model.teacher_encoder=mpvit_tiny) and
    # uses its encoder: the stand-in for ImageNet on the synthetic set (BENCHMARKS.md).
    c.model.init_depth = ""     # DepthNet or MPViT encoder to start stage 1 from
    c.model.init_pose = ""      # PoseNet or ResNet18 encoder to start stage 1 from
    # A trained teacher, which skips the teacher stage: a SegNet (a teacher stage's best) or its
    # encoder alone (tools/convert_checkpoint.py --model segnet_encoder).
    c.model.teacher_checkpoint = ""

    c.batch_size = 4

    c.optim = ml_collections.ConfigDict()
    c.optim.lr = 1e-4
    c.optim.b1 = 0.9
    c.optim.b2 = 0.999

    # Loss weights (borejax.losses.LossWeights); `semantic` is used in stage 2 only.
    c.loss = ml_collections.ConfigDict()
    c.loss.photo = 1.0
    c.loss.geometry = 1.0
    c.loss.boundary = 1.0
    c.loss.theta = 0.1
    c.loss.vartheta = 0.1
    c.loss.semantic = 0.01
    c.loss.smooth = 0.0
    c.loss.normal_l1 = 0.0
    c.loss.mask_rank = 0.0
    c.loss.normal_rank = 0.0

    # Per stage: epochs and steps per epoch (0 = one pass over the training samples).
    # The synthetic default is sized to finish in <= 20 minutes on 2 CPU cores (10-14 minutes
    # with a cold compilation cache, 1.2-1.9 s per stage-1 step at 96x128 on the AVX-512 host;
    # BENCHMARKS.md); lr 2e-4 instead of the paper's 1e-4 for that short schedule.
    c.teacher = ml_collections.ConfigDict(dict(epochs=1, steps_per_epoch=60, lr=3e-4))
    c.stage1 = ml_collections.ConfigDict(dict(epochs=2, steps_per_epoch=85, lr=2e-4))
    c.stage2 = ml_collections.ConfigDict(dict(epochs=1, steps_per_epoch=50, lr=1e-4))

    c.log_every = 10
    c.checkpoint_every = 100  # steps; every epoch end is checkpointed too
    return c


def paper_config(*, height: int, width: int, batch_size: int, val_protocol: str,
                 num_classes: int) -> ml_collections.ConfigDict:
    """A real dataset in SC-Depth's folder layout with the paper's schedule (100 epochs per
    stage, lr 1e-4); `data.root` must be set on the command line."""
    c = base_config()
    c.data.kind = "folder"
    c.data.height, c.data.width = height, width
    c.data.val_protocol = val_protocol
    c.data.num_workers = 4
    c.batch_size = batch_size
    c.model.num_classes = num_classes
    c.teacher.update(epochs=20, steps_per_epoch=0, lr=1e-4)
    c.stage1.update(epochs=100, steps_per_epoch=0, lr=1e-4)
    c.stage2.update(epochs=100, steps_per_epoch=0, lr=1e-4)
    c.log_every = 50
    c.checkpoint_every = 1000
    return c
