"""borejax_deploy: BoRe-Depth's exported DepthNet on a device, without JAX.

``DepthEstimator(onnx_path)`` runs an ``.onnx`` file that ``borejax-export`` wrote (fp32, fp16 or
int8) in ONNX Runtime: ``predict(rgb)`` takes an RGB uint8 frame of any size and returns its
float32 depth at that size, ``point_cloud(depth, K)`` back-projects it. ``prepare`` is the frame
preparation borejax itself trains, evaluates and exports with. Needs numpy, onnxruntime (or
onnxruntime-gpu) and OpenCV; the ``cpu`` extra installs the latter two from PyPI.
"""

from borejax_deploy.estimator import DepthEstimator, Estimator, backproject

__all__ = ["DepthEstimator", "Estimator", "backproject"]
