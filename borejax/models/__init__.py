"""borejax.models: the networks (Flax linen, NHWC). Model code never reads files."""

from borejax.models.depthnet import DepthNet
from borejax.models.efaf import SCE, EFAFDecoder, depth_from_logits, disp_from_logits
from borejax.models.init import init_variables
from borejax.models.layers import normalize_image
from borejax.models.mpvit import ENCODER_CONFIGS, MPViT, MPViTConfig, encoder_config
from borejax.models.posenet import PoseNet
from borejax.models.segnet import SegNet

__all__ = [
    "DepthNet",
    "EFAFDecoder",
    "ENCODER_CONFIGS",
    "MPViT",
    "MPViTConfig",
    "PoseNet",
    "SCE",
    "SegNet",
    "depth_from_logits",
    "disp_from_logits",
    "encoder_config",
    "init_variables",
    "normalize_image",
]
