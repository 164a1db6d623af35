"""The benchmark workload: deterministic sparse 86x65 frames (constants, generator)."""

from __future__ import annotations

import numpy as np

from ..checks import check_int
from ..frames import DEFAULT_FRAME_SIZE

WIDTH, HEIGHT = DEFAULT_FRAME_SIZE
N_PIXELS = WIDTH * HEIGHT  # 5,590
N_WORDS = -(-N_PIXELS // 32)  # 175
FRAME_BYTES = N_WORDS * 4  # 700
OPS_PER_WORD = 3  # and, popcount, add
OPS_PER_COMPARISON = N_WORDS * OPS_PER_WORD  # 525
DENSITIES = {
    27: "0.125 ms indoor",
    90: "0.125 ms outdoor",
    170: "1 ms indoor",
    490: "1 ms outdoor",
}
PRIMARY_DENSITY = 170
METHODS = {
    "flash": "flash_match(rac=True): exact Flash RAC top-1 (ties -> lowest index), JAX",
    "numpy": "np.bitwise_and + np.bitwise_count + sum, exact Flash RAC top-1 (identical indices)",
    "faiss": "faiss.IndexBinaryFlat search k=1: Hamming nearest neighbour (a different "
    "ranking; its Hamming matrix is checked to give Flash's S and indices)",
    "matmul": "dense float32 Q @ R.T on unpacked frames in JAX, exact Flash RAC top-1",
}
GEN_ROWS = 8192  # frames per generator block (the sequence is independent of N)
KEY_SHIFT = 13  # exact RAC key floor(S * 2**26 / M) needs n_pixels <= 2**13


class DisagreementError(AssertionError):
    """A peer returned other indices than the reference: no timing may be reported."""


# --------------------------------------------------------------------------- workload


def density_range(density: int) -> tuple[int, int]:
    """Inclusive range of active pixels per frame for a mean ``density``."""
    half = density // 2
    return density - half, density + half


def _generator_block(seed: int, stream: int, density: int, block: int):
    """Frames ``[block * GEN_ROWS, (block + 1) * GEN_ROWS)`` of one sequence."""
    rng = np.random.default_rng([seed, stream, density, block])
    lo, hi = density_range(density)
    counts = rng.integers(lo, hi + 1, GEN_ROWS)
    bits = np.zeros((GEN_ROWS, N_WORDS * 32), dtype=bool)
    rows = np.arange(GEN_ROWS)
    need = counts.copy()
    have = np.zeros(GEN_ROWS, dtype=np.int64)
    while True:  # draw with replacement, then top up the rows that drew duplicates
        touched = np.flatnonzero(need)
        if touched.size == 0:
            break
        r = np.repeat(rows[touched], need[touched])
        bits[r, rng.integers(0, N_PIXELS, r.size)] = True
        have[touched] = bits[touched].sum(axis=1)
        need = counts - have
    packed = np.packbits(bits, axis=1, bitorder="little").view("<u4").astype(np.uint32)
    return packed, counts.astype(np.int32)


def generate_frames(n: int, density: int, *, seed: int = 0, stream: int = 0, start: int = 0):
    """Frames ``[start, start + n)`` of a deterministic sequence of sparse packed frames.

    Args:
      n: number of frames.
      density: mean active pixels per frame; each frame has exactly ``c``
        distinct active pixels, ``c`` uniform in :func:`density_range`.
      seed: the workload seed.
      stream: 0 for references, 1 for queries (independent sequences).
      start: first frame (so a database can be generated block by block).

    Returns:
      ``(packed, counts)``: uint32 ``(n, 175)`` (bit order of
      :mod:`flash_jax.bits`) and int32 ``(n,)`` active pixels per frame.
    """
    n = check_int("n", n, minimum=0)
    start = check_int("start", start, minimum=0)
    density = check_int("density", density, minimum=1, maximum=N_PIXELS // 2)
    packed = np.empty((n, N_WORDS), np.uint32)
    counts = np.empty(n, np.int32)
    first, stop = start // GEN_ROWS, -(-(start + n) // GEN_ROWS)
    for block in range(first, stop):
        p, c = _generator_block(seed, stream, density, block)
        lo = max(start, block * GEN_ROWS)
        hi = min(start + n, (block + 1) * GEN_ROWS)
        packed[lo - start : hi - start] = p[lo - block * GEN_ROWS : hi - block * GEN_ROWS]
        counts[lo - start : hi - start] = c[lo - block * GEN_ROWS : hi - block * GEN_ROWS]
    return packed, counts


def popcounts(packed: np.ndarray) -> np.ndarray:
    """Active pixels per packed frame, int64 ``(n,)``."""
    return np.bitwise_count(packed).sum(axis=1, dtype=np.int64)
