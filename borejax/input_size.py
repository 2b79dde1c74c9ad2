"""The input sizes the networks accept: height and width positive multiples of 32.

DepthNet, PoseNet and SegNet halve H and W five times in the encoder and double them back in the
decoder, so any other size breaks the skip connections' shapes. A leaf module (no jax), so the
command-line programs check their flags before loading anything.
"""

from __future__ import annotations

MULTIPLE = 32


def is_valid(v: int) -> bool:
    """Whether ``v`` is a height or width the networks accept."""
    return v > 0 and v % MULTIPLE == 0


def nearest(v: int) -> int:
    """The accepted size nearest to ``v`` (at least 32), to suggest in messages."""
    return max(MULTIPLE, round(v / MULTIPLE) * MULTIPLE)


def problem(flag: str, v: int) -> str | None:
    """None when ``v`` is accepted, else a message naming ``flag`` and what is expected."""
    if is_valid(v):
        return None
    return f"{flag} {v}: the network needs a positive multiple of {MULTIPLE} (e.g. {nearest(v)})"
