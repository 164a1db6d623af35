"""Chunk and batch sizes of the kernels (search, distances, transposed, sharding): shared checks."""

from __future__ import annotations

import numpy as np


def next_pow2(n: int) -> int:
    """The smallest power of two >= ``n`` (1 for ``n <= 1``)."""
    return 1 << max(0, int(n - 1).bit_length())


def check_chunk(ref_chunk, *, minimum: int = 1, name: str = "ref_chunk") -> int:
    """``ref_chunk`` as an int; ValueError naming ``name`` unless a power of two >= ``minimum``."""
    if (
        isinstance(ref_chunk, bool)
        or not isinstance(ref_chunk, int | np.integer)
        or ref_chunk < minimum
        or ref_chunk & (ref_chunk - 1)
    ):
        need = "a positive power of two" if minimum <= 1 else f"a power of two >= {minimum}"
        raise ValueError(f"{name} must be {need}, got {ref_chunk!r}")
    return int(ref_chunk)


def check_positive(name: str, value) -> int:
    """``value`` as an int, or ValueError naming ``name`` unless it is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)
