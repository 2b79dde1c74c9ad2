"""Shared test fixtures: the golden reference files live in ../shared/golden beside the checkout."""

import os
import pathlib

import numpy as np
import pytest

# The `python -m borejax.train` runs in these tests are tiny and compile-bound: under jemalloc the
# suite took 847-882 s against 780 s without (BENCHMARKS.md), so they keep glibc malloc. The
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
