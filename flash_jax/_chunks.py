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


def check_top_k(top_k, n_refs: int) -> int:
    """``top_k`` (None = 1) as an int, or ValueError unless ``1 <= top_k <= n_refs``."""
    k = 1 if top_k is None else top_k
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise ValueError(f"top_k must be a positive integer or None, got {top_k!r}")
    if k > n_refs:
        raise ValueError(f"top_k={k} exceeds the database size {n_refs}")
    return int(k)


def check_same_words(query_words: int, ref_words: int, refs: str = "the references have") -> None:
    """ValueError unless queries and references have the same words per packed frame."""
    if query_words != ref_words:
        raise ValueError(
            f"queries have {query_words} words per frame but {refs} {ref_words}: "
            "they were built with different frame sizes"
        )
