"""The suite's one helper for tiers and xdist groups.

Every test module is an xdist group of its own (tests/conftest.py), so module fixtures are built
once per suite run. `slow(group)` puts a test in the slow tier (`-m "not slow"` leaves it out) and,
with a group name, pins it to one worker with the other tests of that group: for tests of one
module that share an expensive fixture but should run beside the module's other tests, not after
them on the same worker.

    @slow()                               # a test
    @slow("train_smoke")                  # a test, with its group
    pytestmark = slow("wheel")            # a whole module
    pytest.param(case, marks=slow())      # one parameter
"""

from __future__ import annotations

import pytest


class Marks(list):
    """A list of marks that also works as a decorator."""

    def __call__(self, test):
        for mark in self:
            test = mark(test)
        return test


def slow(group: str | None = None) -> Marks:
    marks = Marks([pytest.mark.slow])
    if group is not None:
        marks.append(pytest.mark.xdist_group(group))
    return marks


def group(name: str) -> Marks:
    """Only the xdist group (a fast-tier test sharing a fixture with the group's other tests)."""
    return Marks([pytest.mark.xdist_group(name)])
