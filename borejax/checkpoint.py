"""Inference weights on disk: an orbax checkpoint of a variables dict plus `borejax.json` metadata.

Layout of a checkpoint directory `DIR`:

    DIR/borejax.json   {"model": "depthnet", "encoder": "mpvit_tiny", ...}
    DIR/variables/     orbax PyTree checkpoint of {"params": ..., "batch_stats": ...}

`save_variables` writes everything under a temporary name beside `DIR` and renames it into place,
so a reader never sees half a checkpoint. `load_variables` also accepts a training workdir, whose
best inference weights live in `WORKDIR/export/depthnet`. `check_fits` is the one check that
loaded variables fit a model (train's starting weights, teacher and resume, infer, evaluate,
export).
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


class MismatchError(ValueError):
    """Loaded variables that do not fit the model they are meant for."""


def _shapes(tree: Any, prefix: str = "") -> dict[str, tuple[int, ...]]:
    """"a/b/c" -> shape of every leaf of nested mappings (arrays, or anything with a shape); a
    flat mapping with tuple keys (`convert.expected_shapes`) is read the same way."""
    if isinstance(tree, Mapping):
        out: dict[str, tuple[int, ...]] = {}
        for k, v in tree.items():
            name = "/".join(k) if isinstance(k, tuple) else str(k)
            out.update(_shapes(v, f"{prefix}/{name}" if prefix else name))
        return out
    return {prefix: tuple(tree) if isinstance(tree, tuple) else tuple(np.shape(tree))}


def check_fits(path: str | os.PathLike, loaded: Mapping[str, Any], fresh: Mapping[str, Any], what: str,
               hint: str = "") -> None:
    """The one check that a checkpoint fits a model: `loaded` must have the variable names and
    shapes of `fresh` (e.g. `jax.eval_shape` of the model's init). Otherwise MismatchError naming
    the folder, `what` it should hold, the first missing, unexpected and mis-shaped variables,
    and `hint` (what to do, e.g. the converter command)."""
    got, want = _shapes(loaded), _shapes(fresh)
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    wrong = sorted(k for k in set(want) & set(got) if want[k] != got[k])
    if not (missing or extra or wrong):
        return

    def first(names: list[str]) -> str:
        return names[0] + (f" (+{len(names) - 1} more)" if len(names) > 1 else "")

    detail = [f"missing {first(missing)}"] if missing else []
    if extra:
        detail.append(f"unexpected {first(extra)}")
    if wrong:
        detail.append(f"{wrong[0]} has shape {got[wrong[0]]}, expected {want[wrong[0]]}")
    raise MismatchError(f"{path}: variables do not fit {what}: " + "; ".join(detail) + (f"; {hint}" if hint else ""))


def copy_into_place(source: str | os.PathLike, target: str | os.PathLike) -> None:
    """Replace the folder `target` with a copy of `source`, renamed into place (a training run's
    final best weights into WORKDIR/export)."""
    source, target = pathlib.Path(source), pathlib.Path(target)
    tmp = target.with_name(target.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(source, tmp)
    shutil.rmtree(target, ignore_errors=True)
    os.replace(tmp, target)
