"""Running one O(n) numpy pass over contiguous ranges on the machine's cores.

numpy releases the GIL inside its loops (copies, field writes, comparisons,
reductions on numeric dtypes), so disjoint ranges of one array processed by
Python threads run concurrently. :func:`map_ranges` splits ``[0, n)`` into
at most :func:`worker_count` contiguous ranges whose bounds are multiples
of ``block``, runs ``fn(lo, hi)`` on each (one range in the calling thread),
and returns the results in range order. Each range must write only its own
part of any output: then the result is the same, bit for bit, as one call
``fn(0, n)``; exceptions propagate, that of the lowest range first.

The number of threads is the number of cores this process may run on (its
CPU affinity), never a constant: ranges shorter than ``min_range`` are not
split further, so small inputs run in the calling thread alone and pay no
thread start (~0.1 ms).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

from .checks import check_int

__all__ = ["map_ranges", "run_ranges", "split_ranges", "worker_count"]


def worker_count() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def split_ranges(n: int, *, block: int, min_range: int, workers: int) -> list[tuple[int, int]]:
    """``[0, n)`` as at most ``workers`` contiguous ``(lo, hi)`` ranges.

    Inner bounds are multiples of ``block``; no range is shorter than
    ``min_range`` except when ``n`` itself is (then one range). ``n = 0``
    gives ``[(0, 0)]``.

    Raises:
      TypeError: an argument that is not an integer (bools refused).
      ValueError: ``n < 0``, or ``block``, ``min_range`` or ``workers`` below 1.
    """
    n = check_int("n", n, minimum=0)
    block = check_int("block", block, minimum=1)
    min_range = check_int("min_range", min_range, minimum=1)
    workers = check_int("workers", workers, minimum=1)
    parts = max(1, min(workers, n // min_range))
    if parts == 1:
        return [(0, n)]
    blocks = -(-n // block)
    bounds = [min(n, (blocks * i // parts) * block) for i in range(parts + 1)]
    bounds[-1] = n
    return [(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True) if hi > lo]


def map_ranges(fn, n: int, *, block: int, min_range: int, workers: int | None = None) -> list:
    """``[fn(lo, hi) for (lo, hi) in ranges]``, the ranges run concurrently.

    Args:
      fn: called as ``fn(lo, hi)`` once per range; must touch only its range
        of any shared output.
      n: the length to split.
      block: inner range bounds are multiples of this (e.g. the caller's
        cache block, so blocked loops stay aligned).
      min_range: the shortest range worth a thread.
      workers: at most this many ranges (default :func:`worker_count`).

    Returns:
      The results in range order (one element when ``n < 2 * min_range``).
    """
    workers = worker_count() if workers is None else workers
    return run_ranges(fn, split_ranges(n, block=block, min_range=min_range, workers=workers))


def run_ranges(fn, ranges: list[tuple[int, int]]) -> list:
    """``[fn(lo, hi) for (lo, hi) in ranges]``, all but the first in new threads."""
    if len(ranges) == 1:
        return [fn(*ranges[0])]
    with ThreadPoolExecutor(len(ranges) - 1) as pool:
        futures = [pool.submit(fn, lo, hi) for lo, hi in ranges[1:]]
        first = fn(*ranges[0])
        return [first] + [f.result() for f in futures]
