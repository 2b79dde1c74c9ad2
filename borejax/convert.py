"""Official PyTorch state dicts → borejax variables.

The mapping is an ordered list of rules on PyTorch key names (drop, alias, rename, reshape),
followed by one generic step: `a.b.0.c.weight` → module path `a/b_0/c` and leaf `kernel` / `scale`
(whichever the freshly initialised borejax model has there), `bias`, or the BatchNorm statistics
`mean` / `var` in `batch_stats`. Every converted array is checked against the shape of a freshly
initialised model; an unmatched, missing or mis-shaped key is an error that names the key (and
both shapes). Layouts: conv OIHW → HWIO, linear (out, in) → (in, out).

Sources (see `load_state_dict`): BoRe-Depth Lightning `.ckpt` (`state_dict`, `depth_net.` /
`pose_net.` prefixes; a plain depth-only state dict works too), MPViT ImageNet `.pth` (`model`,
classification head dropped), MMSegmentation checkpoints (`state_dict`, `backbone.` prefix),
torchvision's ResNet18 (`model="posenet_encoder"`: first conv repeated over the stacked frames and
divided by their number, fc dropped) and `.npz` files of a state dict. torch is imported only to
read `.pth` / `.ckpt` files.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import re
from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from borejax.models import DepthNet, MPViT, PoseNet, encoder_config
from borejax.models.mpvit import ENCODER_CONFIGS
from borejax.models.posenet import ResnetEncoder


class ConversionError(ValueError):
    """A state dict does not fit the borejax model; the message lists every offending key."""


@dataclasses.dataclass(frozen=True)
class Rule:
    """One step on a PyTorch key. `action`:

    - "drop": the key is not part of the borejax model (`why` says why);
    - "alias": the key names the same tensor as `replace` (regex substitution); the values must
      be equal, and the tensor is stored once;
    - "rename": substitute and go on with the next rules;
    - "reshape": `fn(array, torch_shape_expected)` → array, for a key whose layout differs.
    """

    pattern: str
    action: str
    replace: str = ""
    why: str = ""
    fn: Callable[[np.ndarray, tuple[int, ...]], np.ndarray] | None = None

    def matches(self, key: str) -> bool:
        return re.search(self.pattern, key) is not None

    def apply(self, key: str) -> str:
        return re.sub(self.pattern, self.replace, key)


def _repeat_input_channels(arr: np.ndarray, expected: tuple[int, ...]) -> np.ndarray:
    """ImageNet first conv (O, 3, k, k) → (O, 3·n, k, k) for n stacked frames, divided by n."""
    if arr.ndim == 4 and len(expected) == 4 and expected[1] % arr.shape[1] == 0 and arr.shape[1] != expected[1]:
        n = expected[1] // arr.shape[1]
        return np.concatenate([arr] * n, axis=1) / n
    return arr


_DROP_BN_COUNTER = Rule(r"(^|\.)num_batches_tracked$", "drop", why="BatchNorm step counter")
# MHCA layers share their encoder's cpe / crpe; the state dict repeats them under each layer.
_MPVIT_ALIASES = [
    Rule(r"^(.*mhca_blks\.\d+\.)MHCA_layers\.\d+\.(?:factoratt_crpe\.)?(crpe\..*)$", "alias", r"\1\2"),
    Rule(r"^(.*mhca_blks\.\d+\.)MHCA_layers\.\d+\.(cpe\..*)$", "alias", r"\1\2"),
]


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """What one `model` name converts into."""

    module: Callable[[], nn.Module]
    init_args: Callable[[], tuple]
    rules: tuple[Rule, ...]
    # If any key starts with one of these, only those keys are used, with the prefix removed
    # (checked in order): how one checkpoint holding several nets is split.
    source_prefixes: tuple[str, ...] = ()


def _image(n: int = 1) -> tuple:
    return tuple(jnp.zeros((1, 64, 64, 3), jnp.float32) for _ in range(n))


def _encoder_spec(name: str) -> ModelSpec:
    return ModelSpec(
        module=lambda: MPViT(encoder_config(name)),
        init_args=_image,
        rules=(
            _DROP_BN_COUNTER,
            Rule(r"^cls_head\.", "drop", why="ImageNet classification head"),
            *_MPVIT_ALIASES,
        ),
        source_prefixes=("backbone.", "depth_net.encoder.", "encoder."),
    )


def _specs(encoder: str) -> dict[str, ModelSpec]:
    specs = {
        "depthnet": ModelSpec(
            module=lambda: DepthNet(encoder=encoder),
            init_args=_image,
            rules=(
                _DROP_BN_COUNTER,
                Rule(r"^decoder\.globalattentions\.4\.", "drop",
                     why="built by the official decoder but never used in its forward pass"),
                *_MPVIT_ALIASES,
            ),
            source_prefixes=("depth_net.",),
        ),
        "posenet": ModelSpec(
            module=PoseNet,
            init_args=lambda: _image(2),
            rules=(_DROP_BN_COUNTER, Rule(r"^encoder\.encoder\.fc\.", "drop", why="unused classifier")),
            source_prefixes=("pose_net.",),
        ),
        # torchvision ResNet18 (or a PoseNet's encoder) → variables of `PoseNet`'s "encoder" sub-tree.
        "posenet_encoder": ModelSpec(
            module=ResnetEncoder,
            init_args=lambda: (jnp.zeros((1, 64, 64, 6), jnp.float32),),
            rules=(
                _DROP_BN_COUNTER,
                Rule(r"^(?!encoder\.)", "rename", "encoder."),
                Rule(r"^encoder\.fc\.", "drop", why="ImageNet classifier"),
                Rule(r"^encoder\.conv1\.weight$", "reshape", fn=_repeat_input_channels),
            ),
            source_prefixes=("pose_net.encoder.", "encoder."),
        ),
    }
    for name in ENCODER_CONFIGS:
        specs[name] = _encoder_spec(name)
    specs["segnet_encoder"] = _encoder_spec("mpvit_tiny_mlp4")
    return specs


MODEL_NAMES = tuple(sorted(_specs("mpvit_tiny")))


def _to_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor; no torch import needed
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _select(state_dict: Mapping[str, np.ndarray], prefixes: tuple[str, ...]) -> dict[str, np.ndarray]:
    for prefix in prefixes:
        if any(k.startswith(prefix) for k in state_dict):
            return {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}
    return dict(state_dict)


def _module_path(key: str) -> tuple[tuple[str, ...], str]:
    """`encoder.stem.0.conv.weight` → (("encoder", "stem_0", "conv"), "weight")."""
    parts: list[str] = []
    for part in key.split("."):
        if part.isdigit() and parts:
            parts[-1] = f"{parts[-1]}_{part}"
        else:
            parts.append(part)
    return tuple(parts[:-1]), parts[-1]


def _torch_layout(shape: tuple[int, ...], leaf: str) -> tuple[int, ...]:
    if leaf == "kernel" and len(shape) == 4:  # HWIO → OIHW
        return (shape[3], shape[2], shape[0], shape[1])
    if leaf == "kernel" and len(shape) == 2:  # (in, out) → (out, in)
        return (shape[1], shape[0])
    return tuple(shape)


def _from_torch_layout(arr: np.ndarray, leaf: str) -> np.ndarray:
    if leaf == "kernel" and arr.ndim == 4:
        return np.transpose(arr, (2, 3, 1, 0))
    if leaf == "kernel" and arr.ndim == 2:
        return arr.T
    return arr


def _target_leaf(path: tuple[str, ...], name: str, targets: Mapping[tuple[str, ...], Any]) -> tuple[str, ...] | None:
    candidates = {
        "weight": [("params", *path, "kernel"), ("params", *path, "scale")],
        "bias": [("params", *path, "bias")],
        "running_mean": [("batch_stats", *path, "mean")],
        "running_var": [("batch_stats", *path, "var")],
    }.get(name, [])
    for c in candidates:
        if c in targets:
            return c
    return None


@functools.lru_cache(maxsize=None)
def _expected_shapes(model: str, encoder: str) -> tuple[tuple[tuple[str, ...], tuple[int, ...]], ...]:
    spec = _get_spec(model, encoder)
    module = spec.module()
    shapes = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *spec.init_args()))
    return tuple((k, tuple(v.shape)) for k, v in traverse_util.flatten_dict(shapes).items())


def expected_shapes(model: str, *, encoder: str = "mpvit_tiny") -> dict[tuple[str, ...], tuple[int, ...]]:
    """Flat variable path → shape of a freshly initialised model (traced once, never computed)."""
    return dict(_expected_shapes(model, encoder))


def _get_spec(model: str, encoder: str) -> ModelSpec:
    specs = _specs(encoder)
    if model not in specs:
        raise ValueError(f"unknown model {model!r}; expected one of {sorted(specs)}")
    return specs[model]


def from_torch(state_dict: Mapping[str, Any], model: str, *, encoder: str = "mpvit_tiny",
               dtype: Any = np.float32) -> dict:
    """Map a PyTorch state dict onto borejax variables `{"params": ..., "batch_stats": ...}`.

    `state_dict` maps PyTorch key names to numpy arrays or torch tensors. `model` is "depthnet",
    "posenet", "posenet_encoder" (→ the variables of `PoseNet`'s `encoder` sub-module), an encoder
    config name ("mpvit_tiny", …, "mpvit_tiny_mlp4") or "segnet_encoder" (= "mpvit_tiny_mlp4"),
    both → `MPViT` variables (e.g. `SegNet`'s or `DepthNet`'s "encoder" sub-tree). `encoder` picks
    DepthNet's encoder size; `dtype` that of the arrays returned (float64 keeps a float64 network's
    values exactly). Raises ConversionError naming every unmatched, missing, mis-shaped or
    inconsistent key.
    """
    spec = _get_spec(model, encoder)
    targets = expected_shapes(model, encoder=encoder)
    source = _select({k: _to_numpy(v) for k, v in state_dict.items()}, spec.source_prefixes)

    out: dict[tuple[str, ...], np.ndarray] = {}
    errors: list[str] = []
    aliases: list[tuple[str, str, np.ndarray]] = []
    for key in sorted(source):
        arr, name, dropped = source[key], key, False
        reshape: list[Rule] = []
        for rule in spec.rules:
            if not rule.matches(name):
                continue
            if rule.action == "drop":
                dropped = True
                break
            if rule.action == "alias":
                aliases.append((key, rule.apply(name), arr))
                dropped = True
                break
            if rule.action == "rename":
                name = rule.apply(name)
            elif rule.action == "reshape":
                reshape.append(rule)
        if dropped:
            continue
        path, leaf_name = _module_path(name)
        target = _target_leaf(path, leaf_name, targets)
        if target is None:
            errors.append(f"unexpected key {key!r} {tuple(arr.shape)}: no borejax variable for it in {model}")
            continue
        want = _torch_layout(targets[target], target[-1])
        for rule in reshape:
            arr = rule.fn(arr, want)
        if tuple(arr.shape) != want:
            errors.append(f"shape mismatch for {key!r}: checkpoint {tuple(arr.shape)}, "
                          f"borejax expects {want} (as {'/'.join(target)} {targets[target]})")
            continue
        out[target] = np.asarray(_from_torch_layout(arr, target[-1]), dtype=dtype)

    for key, canonical, arr in aliases:
        if canonical not in source:
            errors.append(f"aliased key {key!r} has no canonical key {canonical!r}")
        elif source[canonical].shape != arr.shape or not np.array_equal(source[canonical], arr):
            errors.append(f"aliased key {key!r} {tuple(arr.shape)} differs from {canonical!r} "
                          f"{tuple(source[canonical].shape)}; they must hold the same tensor")

    for target, shape in targets.items():
        if target not in out:
            path = ".".join(re.sub(r"_(\d+)$", r".\1", p) for p in target[1:-1])
            errors.append(f"missing key for {'/'.join(target)} {shape} (PyTorch name like '{path}.*')")
    if errors:
        shown = "\n  ".join(errors[:40])
        more = f"\n  ... and {len(errors) - 40} more" if len(errors) > 40 else ""
        raise ConversionError(f"state dict does not match borejax {model} ({len(errors)} problems):\n  {shown}{more}")
    return traverse_util.unflatten_dict(out)


def load_state_dict(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read a state dict from `.npz` (keys optionally `state_dict/...`), `.pth`, `.pt` or `.ckpt`.

    Unwraps a Lightning `state_dict`, an MPViT ImageNet `model` or an MMSegmentation `state_dict`
    entry. torch is imported only here, for the pickle formats, with `weights_only=True`.
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            keys = data.files
            if any(k.startswith("state_dict/") for k in keys):
                return {k[len("state_dict/"):]: data[k] for k in keys if k.startswith("state_dict/")}
            return {k: data[k] for k in keys}
    if path.suffix in (".pth", ".pt", ".ckpt"):
        try:
            import torch
        except ImportError as e:  # pragma: no cover - depends on the install
            raise ImportError(f"reading {path} needs torch: pip install 'borejax[torch]'") from e
        obj = torch.load(path, map_location="cpu", weights_only=True)
        for wrapper in ("state_dict", "model"):
            if isinstance(obj, Mapping) and wrapper in obj and isinstance(obj[wrapper], Mapping):
                obj = obj[wrapper]
                break
        if not isinstance(obj, Mapping):
            raise ValueError(f"{path}: expected a state dict (a mapping of names to tensors), got {type(obj).__name__}")
        return {k: _to_numpy(v) for k, v in obj.items() if hasattr(v, "shape")}
    raise ValueError(f"{path}: unknown checkpoint format {path.suffix!r}; expected .npz, .pth, .pt or .ckpt")


def nets_in(state_dict: Mapping[str, Any]) -> list[str]:
    """Which BoRe-Depth nets a Lightning state dict holds ("depthnet", "posenet"), by key prefix."""
    found = []
    if any(k.startswith("depth_net.") for k in state_dict):
        found.append("depthnet")
    if any(k.startswith("pose_net.") for k in state_dict):
        found.append("posenet")
    return found
