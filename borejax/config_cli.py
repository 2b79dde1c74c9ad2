"""The `--config` front end of `python -m borejax.train`: config files, overrides, `--help`.

absl and ml_collections' `config_flags` parse the command line. What this module adds:

- `--config NAME` also names a config shipped with borejax (configs/, installed as
  `borejax.configs`), so an installed package runs `--config smoke` from anywhere;
- errors a user can cause name the file or flag: a misspelt `--config.FIELD` gets the config
  file and the closest field names (`config_flags` raises a bare AttributeError that names
  neither), a missing or broken config file says which;
- `--help` lists the chosen config's fields and values.

The file is loaded once (`load_config_file`) and handed to `config_flags.DEFINE_config_dict`:
`DEFINE_config_file` would load it again, after our checks needed it.
"""

from __future__ import annotations

import difflib
import importlib.resources
import importlib.util
import pathlib
from typing import Any

import ml_collections

DEFAULT_CONFIG = "default"


class UsageError(Exception):
    """A bad flag or config file; the message names it."""


def shipped_configs() -> dict[str, pathlib.Path]:
    """borejax's own configs by name ("default", "smoke", ...)."""
    folder = importlib.resources.files("borejax.configs")
    return {f.name[:-3]: pathlib.Path(str(f)) for f in folder.iterdir()
            if f.name.endswith(".py") and not f.name.startswith("_")}


def config_path(arg: str) -> pathlib.Path:
    """The file that `--config ARG` names: a file that exists, else a shipped config by name
    (`smoke`, `smoke.py`, or `configs/smoke.py` run from outside the checkout)."""
    file = pathlib.Path(arg).expanduser()
    if file.is_file():
        return file
    shipped = shipped_configs()
    name = file.name[:-3] if file.name.endswith(".py") else file.name
    if name in shipped and (file.parent == pathlib.Path(".") or file.parent.name == "configs"):
        return shipped[name]
    raise UsageError(f"--config {arg}: no such file, and not one of borejax's configs "
                     f"({', '.join(sorted(shipped))}, in {next(iter(shipped.values())).parent})")


def load_config_file(arg: str) -> ml_collections.ConfigDict:
    """`get_config()` of a config file or shipped config (`config_path`)."""
    file = config_path(arg)
    spec = importlib.util.spec_from_file_location(f"borejax_config_{file.stem}", file)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
        return module.get_config()
    except Exception as exc:  # a user's file: any error in it is theirs to see, named
        raise UsageError(f"--config {arg}: cannot load it ({type(exc).__name__}: {exc})") from None


def config_fields(config: ml_collections.ConfigDict, prefix: str = "") -> list[tuple[str, Any]]:
    """(dotted field name, value) of every leaf of a config, in ConfigDict order (sorted by name)."""
    out = []
    for key, value in config.items():
        if isinstance(value, ml_collections.ConfigDict):
            out.extend(config_fields(value, f"{prefix}{key}."))
        else:
            out.append((prefix + key, value))
    return out


def check_overrides(argv: list[str], config: ml_collections.ConfigDict, path: str) -> None:
    """Every `--config.FIELD` names a field of the config; else a UsageError naming the file and
    the closest fields."""
    names = [name for name, _ in config_fields(config)]
    # a group may be set as a whole (`--config.stage1='{...}'`): every dotted prefix is a field too
    groups = {".".join(parts[:i]) for parts in (n.split(".") for n in names) for i in range(1, len(parts))}
    for a in argv:
        if not a.startswith(("--config.", "--noconfig.")):
            continue
        field = a.split("config.", 1)[1].split("=", 1)[0]
        if field in names or field in groups:
            continue
        near = difflib.get_close_matches(field, names, n=3, cutoff=0.6)
        hint = f"; did you mean {' or '.join(near)}?" if near else "; `--help` lists the fields"
        raise UsageError(f"{a}: {path} has no field {field!r}{hint}")


def _split_config_arg(argv: list[str]) -> tuple[str, list[str]]:
    """(the value of absl's `--config X` / `--config=X` in argv, or the default; argv without it)."""
    path, rest, skip = DEFAULT_CONFIG, [], False
    for i, a in enumerate(argv):
        if skip:
            skip = False
        elif a in ("--config", "-config") and i + 1 < len(argv):
            path, skip = argv[i + 1], True
        elif a.startswith(("--config=", "-config=")):
            path = a.split("=", 1)[1]
        else:
            rest.append(a)
    return path, rest


def parse(argv: list[str], *, doc: str, workdir: str):
    """Parse `[--config FILE|NAME] [--config.FIELD=VALUE ...] [--workdir DIR]`.

    Returns (config, workdir), or None after printing `--help`. Raises UsageError.
    """
    from absl import flags
    from ml_collections import config_flags

    arg, rest = _split_config_arg(list(argv))
    path = str(config_path(arg))  # messages name the file
    config = load_config_file(path)
    if any(a in ("-h", "--help", "--helpfull") for a in rest):
        print(doc)
        print("Flags:")
        print(f"  --config FILE|NAME  training config: a file, or one of borejax's by name "
              f"({', '.join(sorted(shipped_configs()))}; default {DEFAULT_CONFIG})")
        print(f"  --workdir DIR     checkpoints, logs and exports (default {workdir})")
        print("  --config.FIELD=VALUE   override one config field")
        print(f"\nConfig fields of {path} (values as that file sets them):")
        for name, value in config_fields(config):
            print(f"  {name} = {value!r}")
        return None
    check_overrides(rest, config, path)
    values = flags.FlagValues()
    argv0 = ["borejax.train"]
    # ml_collections finds the --config.FIELD overrides by scanning the argv it is given here.
    config_flags.DEFINE_config_dict("config", config, "Training config.", flag_values=values,
                                    lock_config=True, sys_argv=argv0 + rest)
    flags.DEFINE_string("workdir", workdir, "Where checkpoints, logs and exports go.", flag_values=values)
    try:
        values(argv0 + rest)
    except flags.Error as exc:  # the message names the flag
        raise UsageError(str(exc)) from None
    return values.config, values.workdir
