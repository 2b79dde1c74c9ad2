"""borejax.data: datasets, augmentation and the training/evaluation input pipeline.

Everything here is numpy (plus OpenCV / h5py / scipy for file formats); it never imports jax, so
the trainer receives plain numpy batches and worker processes stay light.

- `synthetic`: procedural indoor video renderer and `ensure_default_dataset()`.
- `folders`: the SC-Depth folder layout (training scenes, validation GT, `testing/`).
- `testsets`: NYUv2 labelled `.mat` (654 test images), KITTI Eigen split, iBims-1.
- `transforms`: resize / flip / scale-crop with the intrinsics kept consistent.
- `pipeline`: `TrainLoader` (deterministic, resumable, multi-process, sharded) and `eval_batches`.
"""

from __future__ import annotations

IGNORE_LABEL = 255  # the label pngs' value for unlabelled pixels (skipped by the teacher's loss)


class DataError(ValueError):
    """Bad or missing input data; the message names the file and what was expected."""


def check_not_starting_worker(what: str) -> None:
    """Raise in a spawned worker process (the renderer's, the loader's) that is still importing
    its parent's script: a script that calls `what` at its top level, where the worker would run
    it again instead of starting (and, waiting on its parent's lock, hang)."""
    import multiprocessing

    if getattr(multiprocessing.current_process(), "_inheriting", False):  # what multiprocessing itself checks
        raise DataError(f"{what} was called at a script's top level: the spawned worker processes import that "
                        "script again. Call it under `if __name__ == \"__main__\":`")


_LAZY = {
    "ensure_default_dataset": "borejax.data.synthetic",
    "SyntheticConfig": "borejax.data.synthetic",
    "TrainLoader": "borejax.data.pipeline",
    "eval_batches": "borejax.data.pipeline",
}


def __getattr__(name: str):
    # Lazy re-exports keep `import borejax.data` cheap and free of import cycles.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'borejax.data' has no attribute {name!r}")


__all__ = ["DataError", *sorted(_LAZY)]
