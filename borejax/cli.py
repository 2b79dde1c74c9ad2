"""Console scripts (pyproject's [project.scripts]) and the scripts in the repository's `tools/`.

Each sets the program's CPU defaults (`borejax.runtime.program_defaults`) before JAX starts, then
runs the module's `main()`; the arguments are those of `python -m borejax.train` and of
`python tools/<name>.py`.
"""

from __future__ import annotations

import importlib

from borejax import runtime


def _run(module: str, *, allocator: bool = False, cache: bool = False) -> int:
    runtime.program_defaults(allocator=allocator, cache=cache)
    return importlib.import_module(module).main()


def train() -> int:
    """borejax-train: python -m borejax.train."""
    return _run("borejax.train", allocator=True, cache=True)


def infer() -> int:
    """borejax-infer: python -m borejax.infer."""
    return _run("borejax.infer", cache=True)


def evaluate() -> int:
    """borejax-evaluate: python -m borejax.evaluate."""
    return _run("borejax.evaluate", cache=True)


def export() -> int:
    """borejax-export: tools/export_onnx.py."""
    return _run("borejax.tools.export_onnx")


def convert() -> int:
    """borejax-convert: tools/convert_checkpoint.py."""
    return _run("borejax.tools.convert_checkpoint")


def video_to_dataset() -> int:
    """borejax-video-to-dataset: tools/video_to_dataset.py."""
    return _run("borejax.tools.video_to_dataset")


def pseudo_depth() -> int:
    """borejax-pseudo-depth: tools/make_pseudo_depth.py."""
    return _run("borejax.tools.make_pseudo_depth")
