"""Inference weights on disk: an orbax checkpoint of a variables dict plus `borejax.json` metadata.

Layout of a checkpoint directory `DIR`:

    DIR/borejax.json   {"model": "depthnet", "encoder": "mpvit_tiny", ...}
    DIR/variables/     orbax PyTree checkpoint of {"params": ..., "batch_stats": ...}

`save_variables` writes everything under a temporary name beside `DIR` and renames it into place,
so a reader never sees half a checkpoint. `load_variables` also accepts a training workdir, whose
best inference weights live in `WORKDIR/export/depthnet`.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import uuid
from typing import Any, Mapping

import jax
import numpy as np

METADATA_FILE = "borejax.json"
VARIABLES_DIR = "variables"
WORKDIR_EXPORT = pathlib.Path("export") / "depthnet"


def _plain(tree: Any) -> Any:
    """Nested dicts of numpy arrays (orbax and flax FrozenDicts in, plain dicts out)."""
    if isinstance(tree, Mapping):
        return {str(k): _plain(v) for k, v in tree.items()}
    return np.asarray(jax.device_get(tree))


def save_variables(directory: str | os.PathLike, variables: Mapping[str, Any], metadata: Mapping[str, Any]) -> pathlib.Path:
    """Write `variables` and `metadata` (JSON-serialisable, e.g. `{"model": "depthnet", "encoder":
    "mpvit_tiny"}`) to `directory`, replacing an earlier borejax checkpoint there. Returns the path."""
    import orbax.checkpoint as ocp

    final = pathlib.Path(directory).absolute()
    if final.exists() and not (final / METADATA_FILE).exists():
        raise FileExistsError(f"{final} exists and is not a borejax checkpoint (no {METADATA_FILE}); not overwriting it")
    if "model" not in metadata:
        raise ValueError(f"metadata for {final} must name the 'model', got keys {sorted(metadata)}")
    text = json.dumps(dict(metadata), indent=2, sort_keys=True)  # fail before writing anything
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        tmp.mkdir()
        ocp.PyTreeCheckpointer().save(tmp / VARIABLES_DIR, _plain(variables))
        (tmp / METADATA_FILE).write_text(text + "\n")
        old = None
        if final.exists():
            old = final.parent / f".{final.name}.old-{uuid.uuid4().hex[:8]}"
            final.rename(old)
        tmp.rename(final)
        if old is not None:
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return final


def resolve(directory: str | os.PathLike) -> pathlib.Path:
    """The checkpoint directory itself, or `export/depthnet` inside a training workdir."""
    path = pathlib.Path(directory)
    if (path / METADATA_FILE).exists():
        return path
    if (path / WORKDIR_EXPORT / METADATA_FILE).exists():
        return path / WORKDIR_EXPORT
    if not path.exists():
        raise FileNotFoundError(f"checkpoint directory not found: {path}")
    raise FileNotFoundError(
        f"{path} is not a borejax checkpoint: expected {path / METADATA_FILE} (a checkpoint written by "
        f"borejax.checkpoint.save_variables or tools/convert_checkpoint.py) or a training workdir with "
        f"{path / WORKDIR_EXPORT / METADATA_FILE}"
    )


def load_variables(directory: str | os.PathLike) -> tuple[dict, dict]:
    """Read `(variables, metadata)` from a checkpoint directory or a training workdir."""
    import orbax.checkpoint as ocp

    path = resolve(directory)
    try:
        metadata = json.loads((path / METADATA_FILE).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path / METADATA_FILE}: not valid JSON ({e})") from None
    if not (path / VARIABLES_DIR).is_dir():
        raise FileNotFoundError(f"{path}: missing the orbax variables directory {path / VARIABLES_DIR}")
    variables = _plain(ocp.PyTreeCheckpointer().restore((path / VARIABLES_DIR).absolute()))
    return variables, metadata
