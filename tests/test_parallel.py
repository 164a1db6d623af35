"""Tests for flash_jax.parallel: contiguous ranges run on threads, answers of one pass."""

from __future__ import annotations

import threading

import pytest
from hypothesis import given
from hypothesis import strategies as st

from flash_jax.parallel import map_ranges, run_ranges, split_ranges, worker_count


@given(
    n=st.integers(0, 10_000),
    block=st.integers(1, 300),
    min_range=st.integers(1, 3_000),
    workers=st.integers(1, 9),
)
def test_ranges_cover_the_length_in_order_on_block_bounds(n, block, min_range, workers):
    ranges = split_ranges(n, block=block, min_range=min_range, workers=workers)
    assert ranges[0][0] == 0 and ranges[-1][1] == n
    assert all(a[1] == b[0] for a, b in zip(ranges[:-1], ranges[1:], strict=True))
    assert all(lo < hi for lo, hi in ranges) or ranges == [(0, 0)]
    assert all(lo % block == 0 for lo, _ in ranges)
    assert len(ranges) <= max(1, min(workers, n // min_range))
    if n < 2 * min_range or workers == 1:
        assert ranges == [(0, n)]


def test_results_come_in_range_order_from_several_threads():
    seen = set()

    def part(lo, hi):
        seen.add(threading.get_ident())
        return list(range(lo, hi))

    parts = map_ranges(part, 1000, block=10, min_range=100, workers=4)
    assert len(parts) == 4 and sum(parts, []) == list(range(1000))
    assert len(seen) >= 2  # the calling thread and at least one other
    assert map_ranges(part, 150, block=10, min_range=100, workers=4) == [list(range(150))]


def test_the_lowest_failing_range_raises():
    def part(lo, hi):
        if lo > 0:
            raise ValueError(f"range {lo}")
        return lo

    with pytest.raises(ValueError, match="range 250"):  # ranges at 250, 500, 750 all fail
        run_ranges(part, [(0, 250), (250, 500), (500, 750), (750, 1000)])

    def first_fails(lo, hi):
        raise KeyError(lo)

    with pytest.raises(KeyError, match="0"):
        run_ranges(first_fails, [(0, 1), (1, 2)])


def test_worker_count_is_the_cores_this_process_may_use():
    import os

    expected = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert worker_count() == max(1, expected)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"n": -1}, ValueError, "n must be >= 0"),
        ({"block": 0}, ValueError, "block must be >= 1"),
        ({"min_range": 0}, ValueError, "min_range must be >= 1"),
        ({"workers": 0}, ValueError, "workers must be >= 1"),
        ({"block": 2.0}, TypeError, "block must be an integer"),
        ({"workers": True}, TypeError, "workers must be an integer"),
    ],
)
def test_bad_split_arguments_are_named(kwargs, error, match):
    args = {"n": 10, "block": 2, "min_range": 2, "workers": 2} | kwargs
    n = args.pop("n")
    with pytest.raises(error, match=match):
        split_ranges(n, **args)
    with pytest.raises(error, match=match):
        map_ranges(lambda lo, hi: None, n, **args)
