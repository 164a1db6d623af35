"""Timing one call: median over repeats after a warm-up, compile time, RSS."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

from ..search.dense import compile_count
from .machine import RssSampler

# --------------------------------------------------------------------------- measuring


@dataclass
class Timing:
    first_s: float
    times: list[float]
    output: object = None
    rss_before: int = 0
    rss_peak: int = 0
    new_compile: bool | None = None

    @property
    def median(self) -> float:
        return float(statistics.median(self.times))


def _trace_count() -> int:
    return compile_count()


def measure(fn: Callable, *, repeats: int, slow_s: float, check: Callable | None = None) -> Timing:
    """Warm-up call (RSS sampled, output checked), then ``repeats`` timed calls.

    Calls slower than ``slow_s`` get at most 3 timed runs, slower than
    ``5 slow_s`` at most 2 (the row's ``n_repeats`` says how many).
    """
    traces = _trace_count()
    with RssSampler() as rss:
        t0 = time.perf_counter()
        out = fn()
        first = time.perf_counter() - t0
    after = _trace_count()
    if check is not None:
        check(out)
    times: list[float] = []
    target = repeats
    while len(times) < target:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if times[0] > slow_s:
            target = min(repeats, 3 if times[0] <= 5 * slow_s else 2)
    return Timing(
        first_s=first,
        times=times,
        output=out,
        rss_before=rss.before,
        rss_peak=rss.peak,
        new_compile=None if traces is None else after > traces,
    )
