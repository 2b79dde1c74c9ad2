"""Deployment: DepthNet → ONNX (``borejax.export.onnx``) with exact graph clean-up passes
(``borejax.export.graph``) and the list of op types TensorRT parses (``tensorrt_ops.txt``)."""
