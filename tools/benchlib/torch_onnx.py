"""The official PyTorch DepthNet (tests/reference/nets.py) exported to ONNX as a PyTorch user
would export it, for timing beside borejax's graph in ONNX Runtime.

``torch.onnx.export`` with the TorchScript exporter (``dynamo=False``: the dynamo exporter needs
onnxscript, which borejax does not install), opset 17, static shape, random weights (latency does
not depend on them), no further optimisation: ONNX Runtime's own session optimisations apply, as
they do to borejax's file. Needs the ``torch`` extra.
"""

from __future__ import annotations

import pathlib
import warnings


def export_depthnet(path: str | pathlib.Path, height: int, width: int, batch: int = 1, seed: int = 0) -> pathlib.Path:
    """Write the PyTorch DepthNet at (batch, 3, height, width) to `path`; returns the path."""
    import torch

    from tests.reference import nets

    torch.manual_seed(seed)
    model = nets.DepthNet().eval()
    x = torch.randn(batch, 3, height, width)
    path = pathlib.Path(path)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's constant-folding notes on Slice
        torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17,
                          input_names=["image"], output_names=["depth"])
    return path
