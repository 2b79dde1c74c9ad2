"""borejax.input_size: the sizes the networks accept and the message a program prints otherwise."""

import pytest

from borejax import input_size


@pytest.mark.parametrize("v", [32, 64, 96, 320])
def test_multiples_of_32_are_valid(v):
    assert input_size.is_valid(v)
    assert input_size.problem("--height", v) is None


@pytest.mark.parametrize("v, nearest", [(0, 32), (-64, 32), (1, 32), (50, 64), (100, 96), (112, 128)])
def test_other_sizes_name_the_flag_and_a_valid_size(v, nearest):
    assert not input_size.is_valid(v)
    assert input_size.nearest(v) == nearest
    assert input_size.problem("--width", v) == (
        f"--width {v}: the network needs a positive multiple of 32 (e.g. {nearest})")
