"""Depth for camera frames at their own size, from a borejax checkpoint (JAX) or an ONNX export.

Example::

    from borejax.predict import DepthEstimator
    est = DepthEstimator.from_checkpoint("runs/nyu")       # or .from_onnx("depthnet.onnx")
    depth = est.predict(rgb)                               # (H, W, 3) uint8 -> (H, W) float32
    depths = est.predict_batch([rgb_a, rgb_b])             # one forward pass
    points = est.point_cloud(depth, K)                     # (H, W, 3) camera points

Both kinds share one interface (``borejax_deploy.Estimator``) and one preparation of a frame
(``borejax_deploy.prepare``: crop, resize, the resize back), so a checkpoint and its export see
the same pixels. ``from_onnx`` returns ``borejax_deploy.DepthEstimator``, the class a board runs.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Sequence

import numpy as np

from borejax import input_size
from borejax_deploy import DepthEstimator as OnnxDepthEstimator
from borejax_deploy import Estimator

__all__ = ["DEFAULT_HEIGHT", "DEFAULT_WIDTH", "DepthEstimator", "OnnxDepthEstimator", "UserError", "depth_forward",
           "load_depthnet", "new_forward"]

DEFAULT_HEIGHT, DEFAULT_WIDTH = 256, 320  # the network size when neither the caller nor the checkpoint says


class UserError(Exception):
    """A problem the user can fix (bad flag, missing or unreadable file); printed without a trace."""




def new_forward() -> Callable:
    """A new jitted ``f(model, variables, images) -> depth``: ``images`` (B, H, W, 3) float32 RGB
    in [0, 1], ``depth`` (B, H, W, 1). The model is a static argument (flax modules hash by their
    fields), the variables a traced one. Every copy lowers to the same program, so the persistent
    compilation cache serves all of them."""
    import jax

    from borejax.models import normalize_image

    def apply(model, variables, images):
        return model.apply(variables, normalize_image(images))

    return jax.jit(apply, static_argnums=0)


def load_depthnet(checkpoint: str | os.PathLike) -> tuple[Any, dict, dict]:
    """(DepthNet module, variables, metadata) from a checkpoint folder or a training workdir.

    Raises UserError naming the folder when it is missing, not a DepthNet checkpoint, or holds
    variables whose names / shapes do not fit ``DepthNet(metadata["encoder"])``.
    """
    from borejax import ops
    from borejax.checkpoint import MismatchError, check_fits, load_variables
    from borejax.convert import expected_shapes
    from borejax.models import DepthNet

    try:
        variables, meta = load_variables(checkpoint)
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise UserError(f"--checkpoint {checkpoint}: {exc}") from None
    except Exception as exc:  # orbax raises assorted types for a corrupt folder
        raise UserError(f"--checkpoint {checkpoint}: cannot read the checkpoint ({type(exc).__name__}: {exc})") from None
    if meta.get("model") != "depthnet":
        raise UserError(f"--checkpoint {checkpoint}: holds a {meta.get('model')!r} model, expected 'depthnet'")
    encoder = meta.get("encoder", "mpvit_tiny")
    try:
        model = DepthNet(encoder=encoder, ops=ops.for_backend())
        fresh = expected_shapes("depthnet", encoder=encoder)  # the converter's table of a fresh DepthNet
    except ValueError as exc:  # an encoder name borejax does not know
        raise UserError(f"--checkpoint {checkpoint}: {exc}") from None
    try:
        check_fits(f"--checkpoint {checkpoint}", variables, fresh, f"DepthNet(encoder={encoder!r})")
    except MismatchError as exc:
        raise UserError(str(exc)) from None
    return model, variables, meta


_FORWARD = None


def depth_forward():
    """The jitted ``f(model, variables, images) -> depth`` shared by infer, evaluate and export.

    ``images`` (B, H, W, 3) float32 RGB in [0, 1], ``depth`` (B, H, W, 1). The model is a static
    argument (flax modules hash by their fields), the variables a traced one: every caller with
    the same model and shapes reuses one compilation (:func:`new_forward`'s program).
    """
    global _FORWARD
    if _FORWARD is None:
        _FORWARD = new_forward()
    return _FORWARD


class DepthEstimator(Estimator):
    """A DepthNet in JAX at one network size (``height`` x ``width``, multiples of 32), with a
    jitted forward of its own (compiled once per batch size)."""

    def __init__(self, model: Any, variables: Any, *, height: int, width: int, crop: bool = False):
        import jax

        for flag, v in (("height", height), ("width", width)):
            if msg := input_size.problem(flag, v):
                raise ValueError(msg)
        self.model, self.height, self.width, self.crop = model, int(height), int(width), crop
        self.variables = jax.device_put(variables)
        self._forward = new_forward()

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, height: int | None = None, width: int | None = None,
                        crop: bool = False) -> "DepthEstimator":
        """A checkpoint folder or training workdir (what ``borejax.infer --checkpoint`` takes). The size
        defaults to the one the checkpoint was trained at, else infer's default (256 x 320)."""
        model, variables, meta = load_depthnet(path)
        return cls(model, variables, height=height or int(meta.get("height", DEFAULT_HEIGHT)),
                   width=width or int(meta.get("width", DEFAULT_WIDTH)), crop=crop)

    @staticmethod
    def from_onnx(path: str | os.PathLike, *, providers: Sequence[str] | None = None,
                  crop: bool = False) -> OnnxDepthEstimator:
        """An exported ``.onnx`` file in ONNX Runtime (:class:`borejax_deploy.DepthEstimator`);
        its network size is the file's."""
        return OnnxDepthEstimator(path, providers=providers, crop=crop)

    def __repr__(self) -> str:
        return f"DepthEstimator(JAX {type(self.model).__name__}, {self.height}x{self.width}, crop={self.crop})"

    def forward(self, images: np.ndarray) -> np.ndarray:
        depth = self._forward(self.model, self.variables, np.asarray(images, np.float32))
        return np.asarray(depth)[..., 0]
