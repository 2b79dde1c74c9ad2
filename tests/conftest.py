"""Shared test fixtures and the suite's settings.

- One JAX compilation cache for a suite run, `.test-cache/jax` in the checkout: the xdist workers
  and every subprocess a test starts (which inherit the environment) read and write it, so each
  program compiles once per suite run; a fresh clone (CI) starts cold. `JAX_COMPILATION_CACHE_DIR`
  set by the developer wins.
- Every test module is an xdist group (`--dist loadgroup`), so its module fixtures are built once;
  tests marked with a group of their own (tests/marks.py) keep it. Groups holding slow tests are
  handed out first: they are the long ones, and started last they would leave a worker idle.
- The golden reference files live in ../shared/golden beside the checkout.
"""

import fcntl
import os
import pathlib
import shutil
import sys
import typing

import numpy as np
import pytest

from borejax import runtime

REPO = pathlib.Path(__file__).resolve().parents[1]
JAX_CACHE = REPO / ".test-cache" / "jax"

# Before any test imports JAX (JAX reads the variable when it loads); subprocesses inherit it.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(JAX_CACHE))
pathlib.Path(os.environ["JAX_COMPILATION_CACHE_DIR"]).mkdir(parents=True, exist_ok=True)
# pytest is a program: it takes borejax's XLA:CPU flags as the CLIs do (before any test starts
# JAX), so compiled tests run as the programs do. Quietly: they are the same every run.
runtime.program_defaults(say=lambda line: None)
# tools/benchlib (the bench sections) for the tests.
sys.path.insert(0, str(REPO / "tools"))

# The `python -m borejax.train` runs in these tests are tiny and compile-bound, and compile slower
# under jemalloc (BENCHMARKS.md), so they keep glibc malloc. The
# jemalloc restart has its own test (test_package.py), which drops this setting.
os.environ.setdefault("BOREJAX_JEMALLOC", "0")

GOLDEN_DIR = pathlib.Path(
    os.environ.get("BOREJAX_GOLDEN", pathlib.Path(__file__).resolve().parents[2] / "shared" / "golden")
)


def load_golden(name: str) -> dict:
    """Load a golden .npz; a missing fixture is a failure, never a skip."""
    path = GOLDEN_DIR / name
    if not path.exists():
        pytest.fail(f"golden fixture missing: {path} (set BOREJAX_GOLDEN to its folder)")
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="session")
def golden():
    return load_golden


# ---------------------------------------------------------------------------------------------
# xdist: a group per module, long groups first


def _group(item: pytest.Item) -> str:
    marks = [m.args[0] for m in item.iter_markers("xdist_group")]
    return marks[0] if marks else item.module.__name__


# The longest groups, handed out first in this order: the smoke run before the groups that train
# its programs again from the cache (quantize's checkpoint, the wheel's one-step run), the
# 4-device and two-process runs on the other worker meanwhile.
FIRST = ("train_smoke", "train_devices", "wheel", "tests.test_quantize")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    slow_groups = {_group(item) for item in items if item.get_closest_marker("slow")}

    def rank(item):
        name = _group(item)
        return FIRST.index(name) if name in FIRST else len(FIRST) + (name not in slow_groups)

    # A stable sort: each group's tests stay together and in their order.
    items.sort(key=rank)


# ---------------------------------------------------------------------------------------------
# made once per suite run, shared by the workers


def run_dir(tmp_path_factory) -> pathlib.Path:
    """A folder of this suite run that every xdist worker sees (each worker's basetemp lies in it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def made_once(tmp_path_factory, name: str, make) -> pathlib.Path:
    """`run_dir/name`, made by `make(folder)` in the first worker that asks, under a lock; the
    others wait for it. A folder is moved into place only once `make` returned."""
    root = run_dir(tmp_path_factory)
    target = root / name
    with open(root / f".{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not target.exists():
            partial = root / f".{name}.partial"
            shutil.rmtree(partial, ignore_errors=True)
            partial.mkdir()
            make(partial)
            partial.rename(target)
    return target


@pytest.fixture(scope="session", autouse=True)
def _datasets(tmp_path_factory):
    """The synthetic datasets that training runs render (`BOREJAX_DATA`, and the smoke config's
    beside it) live in the suite run's folder: rendered once per run, shared by the workers and
    the subprocesses, never in the user's ~/.cache."""
    os.environ["BOREJAX_DATA"] = str(run_dir(tmp_path_factory) / "synthetic")


@pytest.fixture(scope="session")
def smoke_root(_datasets) -> pathlib.Path:
    """configs/smoke.py's synthetic set: what `python -m borejax.train --config smoke` trains on."""
    from borejax import config_cli, train_data

    return train_data.dataset_root(config_cli.load_config_file("smoke"))


@pytest.fixture(scope="session")
def micro_checkpoint(tmp_path_factory) -> pathlib.Path:
    """A DepthNet checkpoint with random weights on the reduced encoder (tests.test_infer's recipe,
    seed 0), for the tests of the plumbing around the network."""
    from tests.test_infer import make_checkpoint

    return made_once(tmp_path_factory, "micro_ckpt", lambda d: make_checkpoint(d / "ckpt")) / "ckpt"


class GoldenNet(typing.NamedTuple):
    data: dict  # the fixture's arrays
    state_dict: dict  # its `state_dict/<torch key>` entries, by torch key
    variables: dict  # the state dict converted to borejax variables


def _golden_net(name: str, model: str) -> GoldenNet:
    from borejax import convert

    data = load_golden(name)
    sd = {k[len("state_dict/"):]: v for k, v in data.items() if k.startswith("state_dict/")}
    return GoldenNet(data, sd, convert.from_torch(sd, model))


@pytest.fixture(scope="session")
def golden_depthnet() -> GoldenNet:
    """The official DepthNet fixture (256x320), its state dict and its borejax variables."""
    return _golden_net("depthnet_tiny_256x320.npz", "depthnet")


@pytest.fixture(scope="session")
def golden_posenet() -> GoldenNet:
    """The official PoseNet fixture (256x320), its state dict and its borejax variables."""
    return _golden_net("posenet_r18_256x320.npz", "posenet")
