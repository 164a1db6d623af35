"""Memory is estimated before it is allocated; extreme times and windows give clear errors.

Covers flash_jax.limits, the window arithmetic at the int64 edges (flash_jax.windows)
and the frame builders' refusals (flash_jax.frames). Expected values are written out
with exact Python integers / Fractions, not with the code under test.
"""

from __future__ import annotations

import math
import os
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flash_jax import EVENT_DTYPE, binary_frames, count_frames, make_events, packed_frames
from flash_jax.windows import WindowGrid, window_grid

BUILDERS = [binary_frames, count_frames, packed_frames]
LIMIT_MSG = "exceeds the per-call memory limit"


def _two_events(t0, t1, sensor=(8, 4)):
    return make_events([t0, t1], [0, 1], [0, 1], [1, 0], sensor_size=sensor)


# --------------------------------------------------------------------------- memory limit


@pytest.mark.parametrize("builder", BUILDERS, ids=lambda b: b.__name__)
@pytest.mark.parametrize("window", ["50ns", "1ns", Fraction(1, 1000)], ids=str)
def test_too_many_windows_are_refused_before_allocating(builder, window):
    # two events 1 s apart: 2e7 windows of 50 ns (104 GiB of 86x65 bool frames), 1e9 of 1 ns
    ev = make_events([0, 1_000_000], [0, 1], [0, 1], [1, 0])
    with pytest.raises(ValueError, match=LIMIT_MSG) as exc:
        builder(ev, window)
    assert isinstance(exc.value, MemoryError)  # also a MemoryError for code catching that
    n = 1_000_001 * (20 if window == "50ns" else 1000)  # span [0, 10^6 + 1) us
    msg = str(exc.value)
    assert f"{n:,} windows" in msg and "FLASH_JAX_MAX_BYTES" in msg and "longer window" in msg


@pytest.mark.parametrize("builder", BUILDERS, ids=lambda b: b.__name__)
def test_the_limit_is_exact_and_configurable(builder, monkeypatch):
    # 16x8 frames: 128 px; bytes per window = output + 24 (the float64 starts, computed
    # with at most three 8-byte arrays alive)
    per = {binary_frames: 128, count_frames: 2 * 128, packed_frames: 4 * 4}[builder] + 24
    # packed_frames also holds one block of scratch (here all 100 windows): the block's
    # bools (128 B/window), pack_frames' padded bool copy (4 words * 32) and its words (16)
    scratch = 100 * (128 + 4 * 32 + 16) if builder is packed_frames else 0
    ev = _two_events(0, 99, sensor=(16, 8))  # 100 windows of 1 us
    monkeypatch.setenv("FLASH_JAX_MAX_BYTES", str(100 * per + scratch))
    frames, starts = builder(ev, 1, sensor_size=(16, 8), frame_size=(16, 8))
    assert len(frames) == len(starts) == 100
    monkeypatch.setenv("FLASH_JAX_MAX_BYTES", str(100 * per + scratch - 1))
    with pytest.raises(ValueError, match=f"100 windows of 1 us x {per} B"):
        builder(ev, 1, sensor_size=(16, 8), frame_size=(16, 8))
    # a window subset is what is allocated: 10 windows fit
    frames, _ = builder(ev, 1, sensor_size=(16, 8), frame_size=(16, 8), windows=np.arange(10))
    assert len(frames) == 10


@pytest.mark.parametrize("text", ["abc", "-5", "0", "12 parsecs", "1e-9"])
def test_a_bad_limit_variable_is_named(text, monkeypatch):
    monkeypatch.setenv("FLASH_JAX_MAX_BYTES", text)
    with pytest.raises(ValueError, match="FLASH_JAX_MAX_BYTES"):
        binary_frames(_two_events(0, 10), 1, sensor_size=(8, 4), frame_size=(8, 4))


@pytest.mark.parametrize("text,limit", [("2000", 2000), ("2kB", 2000), ("1KiB", 1024)])
def test_limit_units(text, limit, monkeypatch):
    from flash_jax.limits import memory_limit_bytes

    monkeypatch.setenv("FLASH_JAX_MAX_BYTES", text)
    assert memory_limit_bytes() == limit


def test_window_starts_alone_are_checked():
    grid = WindowGrid(t_start=0, window_us=Fraction(1, 1000), n_windows=10**15)
    with pytest.raises(ValueError, match=LIMIT_MSG):
        grid.starts_us()
    # starts of a few indices need no more than those
    assert grid.starts_us(indices=np.array([0, 3, 10**12])).tolist() == [0.0, 0.003, 1e9]


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 10**7), bpw=st.integers(1, 10**6), limit=st.integers(1, 10**12))
def test_check_allocation_refuses_exactly_above_the_limit(n, bpw, limit):
    import os

    from flash_jax.limits import MemoryLimitError, check_allocation

    os.environ["FLASH_JAX_MAX_BYTES"] = str(limit)
    try:
        if n * bpw > limit:
            with pytest.raises(MemoryLimitError, match=f"{n:,} things"):
                check_allocation("x", n, bpw, unit="things", advice="less")
        else:
            assert check_allocation("x", n, bpw, unit="things", advice="less") == n * bpw
    finally:
        del os.environ["FLASH_JAX_MAX_BYTES"]


# --------------------------------------------------------------------------- huge windows


@pytest.mark.parametrize("builder", BUILDERS, ids=lambda b: b.__name__)
@pytest.mark.parametrize("window", [1e30, "1e30us", 10**40, Fraction(10**30, 3)], ids=str)
def test_huge_windows_give_no_window_not_overflow(builder, window):
    ev = _two_events(5, 1000)
    frames, starts = builder(ev, window, sensor_size=(8, 4), frame_size=(8, 4))
    assert len(frames) == 0 and starts.shape == (0,)


@pytest.mark.parametrize("builder", BUILDERS, ids=lambda b: b.__name__)
def test_windows_of_2_62_us_hold_everything(builder):
    ev = _two_events(5, 1000)
    frames, starts = builder(
        ev, 2**62, sensor_size=(8, 4), frame_size=(8, 4), t_start=0, t_end=2**63
    )
    assert starts.tolist() == [0.0, float(2**62)]
    active = [
        int(np.bitwise_count(f).sum()) if builder is packed_frames else int(f.sum()) for f in frames
    ]
    assert active == [2, 0]


def test_huge_window_index_is_zero_or_minus_one():
    grid = WindowGrid(t_start=0, window_us=Fraction(10**30), n_windows=1)
    t = np.array([-(2**62), -1, 0, 2**62], dtype=np.int64)
    assert grid.index_of(t).tolist() == [-1, -1, 0, 0]
    assert grid.starts_us().tolist() == [0.0]


# --------------------------------------------------------------------------- t_start / t_end


@pytest.mark.parametrize("name", ["t_start", "t_end"])
@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan, np.float64("nan")], ids=str)
def test_non_finite_bounds_are_named(name, value):
    ev = _two_events(0, 100)
    with pytest.raises(ValueError, match=f"{name} must be a finite number"):
        binary_frames(ev, 10, sensor_size=(8, 4), frame_size=(8, 4), **{name: value})


@pytest.mark.parametrize("name", ["t_start", "t_end"])
@pytest.mark.parametrize("value", [2**63, 2**64, -(2**63) - 1, 1e19, -1e19], ids=str)
def test_bounds_outside_int64_are_named(name, value):
    ev = _two_events(0, 100)
    if name == "t_end" and value == 2**63:
        return  # one past the largest timestamp: a valid exclusive end
    with pytest.raises(ValueError, match=f"{name} = .* does not fit int64"):
        window_grid(ev["t"], 10, **{name: value})


def test_timestamps_near_int64_max_are_framed_exactly():
    # a float round trip used to say "t_start must be a whole number" for 2**63 - 3
    top = 2**63 - 1
    ev = make_events(
        np.array([top - 2, top], dtype=np.int64), [0, 3], [1, 2], [1, 1], sensor_size=(4, 4)
    )
    frames, starts = binary_frames(ev, 1, sensor_size=(4, 4), frame_size=(4, 4))
    assert frames.shape == (3, 4, 4)  # [top-2, top+1): the default end is one past the last
    assert [np.argwhere(f).tolist() for f in frames] == [[[1, 0]], [], [[2, 3]]]  # (y, x)
    np.testing.assert_array_equal(starts, np.array([top - 2, top - 1, top], dtype=np.float64))
    packed, _ = packed_frames(ev, 1, sensor_size=(4, 4), frame_size=(4, 4), t_start=top - 2)
    assert packed[:, 0].tolist() == [1 << 4, 0, 1 << 11]


def test_a_span_wider_than_int64_is_refused_not_wrapped():
    grid = WindowGrid(t_start=-(2**62) - 5, window_us=Fraction(1), n_windows=1)
    with pytest.raises(ValueError, match="overflows exact int64"):
        grid.index_of(np.array([2**62], dtype=np.int64))


@settings(max_examples=150, deadline=None)
@given(
    t_start=st.integers(-(2**63), 2**63 - 1),
    offsets=st.lists(st.integers(-(2**40), 2**40), min_size=1, max_size=6),
    num=st.integers(1, 10**40),
    den=st.integers(1, 10**6),
)
def test_index_of_equals_exact_floor_or_refuses(t_start, offsets, num, den):
    w = Fraction(num, den)
    t = [min(max(t_start + o, -(2**63)), 2**63 - 1) for o in offsets]
    grid = WindowGrid(t_start=t_start, window_us=w, n_windows=1)
    span = max(abs(x - t_start) for x in t)
    if span * w.denominator > 2**62:
        with pytest.raises(ValueError, match="overflows"):
            grid.index_of(np.array(t, dtype=np.int64))
        return
    got = grid.index_of(np.array(t, dtype=np.int64)).tolist()
    assert got == [math.floor(Fraction(x - t_start) / w) for x in t]


@settings(max_examples=100, deadline=None)
@given(
    t_start=st.one_of(
        st.integers(-(2**64), 2**64),
        st.floats(allow_nan=True, allow_infinity=True),
        st.sampled_from([True, "10", None, 1j]),
    ),
    window=st.one_of(st.floats(min_value=1e-3, max_value=1e40), st.integers(1, 10**40)),
)
def test_frame_builders_fail_only_with_clear_errors(t_start, window):
    # whatever the bound and the window: a result, or a ValueError/TypeError naming the problem
    # (capped at 64 MiB: under the default limit, half the physical memory, a bound far
    # before the events could allocate gigabytes of empty frames and exhaust the machine)
    ev = np.array([(0, 0, 0, 1), (50, 1, 1, 0)], dtype=EVENT_DTYPE)
    os.environ["FLASH_JAX_MAX_BYTES"] = str(64 << 20)
    try:
        frames, starts = packed_frames(
            ev, window, sensor_size=(4, 4), frame_size=(4, 4), t_start=t_start
        )
    except (ValueError, TypeError) as err:
        assert "t_start" in str(err) or "window" in str(err) or "limit" in str(err), err
        return
    finally:
        del os.environ["FLASH_JAX_MAX_BYTES"]
    assert len(frames) == len(starts)


def test_check_allocation_counts_and_checks_fixed_bytes(monkeypatch):
    from flash_jax.limits import MemoryLimitError, check_allocation

    monkeypatch.setenv("FLASH_JAX_MAX_BYTES", "1000")
    assert check_allocation("x", 10, 50, unit="things", advice="less", fixed_bytes=500) == 1000
    with pytest.raises(MemoryLimitError, match=r"10 things x 50 B \+ 501 B scratch"):
        check_allocation("x", 10, 50, unit="things", advice="less", fixed_bytes=501)
    with pytest.raises(ValueError, match="fixed_bytes must be >= 0"):
        check_allocation("x", 10, 50, unit="things", advice="less", fixed_bytes=-1)
