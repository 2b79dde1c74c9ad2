"""Depth for camera frames at their own size: the interface, and its ONNX Runtime implementation.

Example::

    from borejax_deploy import DepthEstimator
    est = DepthEstimator("depthnet.onnx")          # TensorRT, else CUDA, else CPU
    depth = est.predict(rgb)                       # (H, W, 3) uint8 -> (H, W) float32
    points = est.point_cloud(depth, K)             # (H, W, 3) camera points

The exported graph (``borejax.export.onnx``) takes ``image`` float32 (N, 3, H, W) RGB in [0, 1] and
normalises inside, so a frame goes in as :func:`borejax_deploy.prepare.network_input` makes it,
transposed to NCHW. ``borejax.predict.DepthEstimator.from_checkpoint`` is the same interface over
the JAX model.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from borejax_deploy import prepare

__all__ = ["Estimator", "DepthEstimator", "PROVIDER_ORDER", "backproject", "choose_providers"]

# The fastest first; TensorRT and CUDA are present with onnxruntime-gpu (or a board's build).
PROVIDER_ORDER = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
_SHORT_NAMES = {"tensorrt": "TensorrtExecutionProvider", "trt": "TensorrtExecutionProvider",
                "cuda": "CUDAExecutionProvider", "cpu": "CPUExecutionProvider"}


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth → (H, W, 3) camera points: pixel (u, v) ↦ ((u−cx)·z/fx, (v−cy)·z/fy, z),
    with the skew term of K honoured."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    z = depth.astype(np.float64)
    return np.stack([x * z, y * z, z], axis=-1)


class Estimator:
    """predict / predict_batch / point_cloud over a network of a fixed input size.

    A subclass sets ``height``, ``width`` (the network size) and ``crop`` and implements
    :meth:`forward`; the preparation around it is :mod:`borejax_deploy.prepare`'s.
    """

    height: int
    width: int
    crop: bool = False

    def forward(self, images: np.ndarray) -> np.ndarray:
        """(B, height, width, 3) float32 RGB in [0, 1] → (B, height, width) float32 depth."""
        raise NotImplementedError

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        """RGB uint8 (H, W, 3) → float32 (H, W) depth at the frame's size (with ``crop``: at the
        size of its centred window of the network's aspect ratio, :func:`prepare.input_box`)."""
        return self.predict_batch([rgb])[0]

    def predict_batch(self, images: Sequence[np.ndarray]) -> list[np.ndarray]:
        """:meth:`predict` of each frame (the frames may differ in size), in one forward pass."""
        images = [np.asarray(img) for img in images]
        if not images:
            return []
        for k, img in enumerate(images):
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ValueError(f"frame {k}: expected an RGB uint8 (H, W, 3) array, got {img.dtype} {img.shape}")
        boxes = [prepare.input_box(img, self.height, self.width, self.crop) for img in images]
        net_in = np.stack([prepare.network_input(img, self.height, self.width, self.crop) for img in images])
        depth = self.forward(net_in)
        return [prepare.resize_back(depth[k], box) for k, box in enumerate(boxes)]

    def window_intrinsics(self, K: np.ndarray, frame_shape: tuple[int, ...]) -> np.ndarray:
        """The K of the pixels :meth:`predict` returns depth for, from the frame's K (float64)."""
        if not self.crop:
            return np.array(K, np.float64)
        y0, x0, _, _ = prepare.centre_crop_box(*frame_shape[:2], self.height, self.width)
        return prepare.crop_intrinsics(K, x0, y0)

    def point_cloud(self, depth: np.ndarray, K: np.ndarray, frame_shape: tuple[int, ...] | None = None) -> np.ndarray:
        """(H, W) depth from :meth:`predict` and the camera's 3x3 K at the frame's size → (H, W, 3)
        float64 camera points (x right, y down, z forward).

        With ``crop`` the depth covers the frame's centred window: give ``frame_shape`` (the
        frame's (H, W)) so that K is moved to the window (:meth:`window_intrinsics`).
        """
        depth = np.asarray(depth)
        K = np.asarray(K, np.float64)
        if depth.ndim != 2:
            raise ValueError(f"depth: expected an (H, W) map, got shape {depth.shape}")
        if K.shape != (3, 3):
            raise ValueError(f"K: expected a 3x3 matrix, got shape {K.shape}")
        if self.crop:
            if frame_shape is None:
                raise ValueError("with crop the depth covers a window of the frame: pass frame_shape, the "
                                 "frame's (H, W), so that K is moved to that window")
            window = prepare.centre_crop_box(*frame_shape[:2], self.height, self.width)[2:]
            if depth.shape != window:
                raise ValueError(f"depth of shape {depth.shape} is not of a {tuple(frame_shape[:2])} frame's "
                                 f"window, {window}")
            K = self.window_intrinsics(K, frame_shape)
        return backproject(depth, K)


def choose_providers(providers: Sequence[str] | None, available: Sequence[str]) -> list[str]:
    """The execution providers to ask for: ``providers`` (full names or tensorrt / cuda / cpu), each
    of which must be available, else the available ones of :data:`PROVIDER_ORDER`."""
    if providers is None:
        chosen = [p for p in PROVIDER_ORDER if p in available]
        return chosen or list(available)
    chosen = [_SHORT_NAMES.get(p.lower(), p) for p in providers]
    missing = [p for p in chosen if p not in available]
    if missing:
        raise ValueError(f"providers {', '.join(missing)}: not in this onnxruntime (it has {', '.join(available)})")
    return chosen


class DepthEstimator(Estimator):
    """An exported DepthNet (``.onnx``: fp32, fp16 or int8) in an ONNX Runtime session.

    ``providers``: execution providers (full names or tensorrt / cuda / cpu) in order of
    preference; by default the available ones of TensorRT, CUDA and CPU, in that order.
    ``provider`` says which one runs the graph. The network size is the file's; a file with a
    fixed batch runs :meth:`predict_batch`'s frames in chunks of that batch.
    """

    def __init__(self, onnx_path: str | os.PathLike, *, providers: Sequence[str] | None = None,
                 crop: bool = False):
        import onnxruntime as ort

        if not os.path.isfile(onnx_path):
            raise FileNotFoundError(f"{onnx_path}: no such ONNX file")
        self.path = os.fspath(onnx_path)
        self.session = ort.InferenceSession(self.path, providers=choose_providers(providers, ort.get_available_providers()))
        # The first provider the session kept (one that fails to load is dropped, with a warning).
        self.provider = self.session.get_providers()[0]
        (inp,), out = self.session.get_inputs(), self.session.get_outputs()
        shape = list(inp.shape)
        if len(shape) != 4 or shape[1] != 3 or not all(isinstance(d, int) for d in shape[2:]):
            raise ValueError(f"{self.path}: expected an input (N, 3, H, W) with a fixed H and W, got {inp.name} {shape}")
        self.input_name, self.output_name = inp.name, out[0].name
        self.height, self.width = int(shape[2]), int(shape[3])
        self.batch = shape[0] if isinstance(shape[0], int) else None  # None: any batch
        self.crop = crop

    def __repr__(self) -> str:
        return (f"DepthEstimator({self.path!r}, {self.height}x{self.width}, batch {self.batch or 'any'}, "
                f"provider {self.provider}, crop={self.crop})")

    def forward(self, images: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(np.asarray(images, np.float32).transpose(0, 3, 1, 2))
        if self.batch is None:
            return self.session.run([self.output_name], {self.input_name: x})[0][:, 0]
        n = len(x)
        pad = -n % self.batch  # a short last chunk is padded to the file's batch
        x = np.concatenate([x, np.zeros((pad,) + x.shape[1:], np.float32)]) if pad else x
        depth = [self.session.run([self.output_name], {self.input_name: x[i:i + self.batch]})[0][:, 0]
                 for i in range(0, len(x), self.batch)]
        return np.concatenate(depth)[:n]
