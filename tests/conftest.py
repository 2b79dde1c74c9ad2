"""Shared test fixtures: the golden reference files live in ../shared/golden beside the checkout."""

import os
import pathlib
import sys

import numpy as np
import pytest

from borejax import runtime

# pytest is a program: it takes borejax's XLA:CPU flags as the CLIs do (before any test starts
# JAX), so compiled tests run as the programs do. Quietly: they are the same every run.
runtime.program_defaults(say=lambda line: None)
# tools/benchlib (the bench sections) for the tests.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tools"))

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
