"""Tests for flash_jax.windows: exact window durations and the window grid.

The drift test checks window membership and window starts around index 10^6
against exact ``Fraction`` arithmetic written out in the test.
"""

from __future__ import annotations

import math
from decimal import Decimal
from fractions import Fraction

import numpy as np
import pytest

from flash_jax.windows import WindowGrid, as_window_us, window_grid


@pytest.mark.parametrize(
    "value,expected",
    [
        (15.625, Fraction(125, 8)),
        (1, Fraction(1)),
        (125, Fraction(125)),
        (0.125, Fraction(1, 8)),
        (0.1, Fraction(1, 10)),
        (np.float64(31.25), Fraction(125, 4)),
        (np.int64(1000), Fraction(1000)),
        (Fraction(1, 3), Fraction(1, 3)),
        (Fraction(125, 8), Fraction(125, 8)),
        (Decimal("15.625"), Fraction(125, 8)),
        ("15.625us", Fraction(125, 8)),
        ("15.625 µs", Fraction(125, 8)),
        ("15.625", Fraction(125, 8)),
        ("0.015625ms", Fraction(125, 8)),
        ("0.125ms", Fraction(125)),
        (" 0.75 ms ", Fraction(750)),
        ("1ms", Fraction(1000)),
        ("1s", Fraction(10**6)),
        ("0.5s", Fraction(500_000)),
        ("500ns", Fraction(1, 2)),
        ("15625ns", Fraction(125, 8)),
        ("1e3us", Fraction(1000)),
        (".5ms", Fraction(500)),
    ],
    ids=lambda v: repr(v),
)
def test_as_window_us_parses(value, expected):
    got = as_window_us(value)
    assert isinstance(got, Fraction)
    assert got == expected


def test_paper_window_sizes_are_exact():
    # the paper's windows, 0.015625 ... 1 ms; each is 1000 * ms as an exact fraction.
    for ms in ("0.015625", "0.03125", "0.0625", "0.125", "0.25", "0.5", "0.75", "1"):
        assert as_window_us(f"{ms}ms") == Fraction(ms) * 1000
        assert as_window_us(float(ms) * 1000) == Fraction(ms) * 1000


@pytest.mark.parametrize(
    "value",
    [0, 0.0, -1, -15.625, Fraction(-1, 8), Fraction(0), Decimal("0"), "0us", "0"],
    ids=lambda v: repr(v),
)
def test_non_positive_rejected(value):
    with pytest.raises(ValueError, match="positive"):
        as_window_us(value)


@pytest.mark.parametrize(
    "value",
    [
        float("nan"),
        float("inf"),
        -float("inf"),
        np.float64("nan"),
        Decimal("NaN"),
        Decimal("Infinity"),
    ],
    ids=lambda v: repr(v),
)
def test_non_finite_rejected(value):
    with pytest.raises(ValueError):
        as_window_us(value)


@pytest.mark.parametrize(
    "value",
    ["", "abc", "nan", "inf", "-5us", "1 hour", "5 m", "1.2.3ms", "ms", "15,625us", "1us2"],
    ids=lambda v: repr(v),
)
def test_garbage_strings_rejected(value):
    with pytest.raises(ValueError):
        as_window_us(value)


@pytest.mark.parametrize("value", [None, True, False, [1], (1,), b"1ms", 1j], ids=lambda v: repr(v))
def test_unsupported_types_rejected(value):
    with pytest.raises(TypeError):
        as_window_us(value)


# Absurd windows (issue 21): every entry point refuses them with a ValueError naming the
# window as the user wrote it, never an OverflowError or a hang on 10**huge.
ABSURD_WINDOWS = [
    ("1e-400us", "too fine"),
    ("1e400us", "too long"),
    ("1e999999999us", "too long"),  # must not build 10**999999999
    ("1e-999999999ms", "too fine"),
    ("1e-19us", "too fine"),  # denominator 10**19 > 2**62
    ("1e-17ns", "too fine"),  # the unit is applied exactly: 1e-20 us (1e-10 ns is fine below)
    ("nan ms", "cannot parse"),
    ("inf", "cannot parse"),
    ("-1us", "positive"),
    ("-0.5ms", "positive"),
    ("0us", "positive"),
    ("0e999999999us", "positive"),
    (1e-320, "too fine"),
    (5e-324, "too fine"),
    (-1.0, "positive"),
    (Decimal("1e-999999"), "too fine"),
    (Decimal("1e999999"), "too long"),
    (Decimal("sNaN"), "finite"),
    (Decimal("-1"), "positive"),
    (Fraction(1, 2**63), "too fine"),
    (Fraction(10**400), "too long"),
    (10**400, "too long"),
    (np.longdouble("1e-4000") if np.finfo(np.longdouble).tiny < 1e-4000 else 1e-320, "too fine"),
    (np.longdouble("1e4000") if np.finfo(np.longdouble).max > 1e308 else 10**400, "too long"),
    ("1" + "0" * 5000 + "us", "too long"),
]


@pytest.mark.parametrize("value, match", ABSURD_WINDOWS, ids=lambda v: repr(v)[:30])
def test_absurd_windows_are_value_errors_naming_the_window(value, match):
    from flash_jax.events import make_events
    from flash_jax.frames import binary_frames
    from flash_jax.metrics import event_statistics

    ev = make_events([0, 5, 10], [0, 1, 2], [0, 0, 0], [1, 1, 1], sensor_size=(4, 4))
    for call in (
        lambda: as_window_us(value),
        lambda: binary_frames(ev, value, sensor_size=(4, 4), frame_size=(4, 4)),
        lambda: event_statistics(ev, [value], sensor_size=(4, 4), frame_size=(4, 4)),
    ):
        with pytest.raises(ValueError, match=match) as info:
            call()
        name = value if isinstance(value, str) else repr(value)
        assert name[:40] in str(info.value) or "..." in str(info.value), str(info.value)


@pytest.mark.parametrize(
    "value, expected",
    [
        ("1e-18us", Fraction(1, 10**18)),
        ("1e-10ns", Fraction(1, 10**13)),
        ("1e30us", Fraction(10**30)),
        ("1e300s", Fraction(10**306)),
        (1e308, Fraction(10**308)),
        (Fraction(1, 2**62), Fraction(1, 2**62)),
        ("+2ms", Fraction(2000)),
    ],
    ids=lambda v: repr(v)[:30],
)
def test_extreme_but_usable_windows_are_exact(value, expected):
    assert as_window_us(value) == expected


def test_a_window_longer_than_the_stream_has_no_complete_window():
    from flash_jax.events import make_events
    from flash_jax.frames import binary_frames

    ev = make_events([0, 5, 10], [0, 1, 2], [0, 0, 0], [1, 1, 1], sensor_size=(4, 4))
    for window in ("1e30us", 1e308, "12us"):  # the stream spans [0, 11)
        frames, starts = binary_frames(ev, window, sensor_size=(4, 4), frame_size=(4, 4))
        assert frames.shape == (0, 4, 4) and starts.shape == (0,)


# --- window_grid ------------------------------------------------------------------------


def test_grid_defaults_first_event_and_last_plus_one():
    t = np.array([100, 103, 109, 119], dtype=np.int64)
    grid = window_grid(t, 5)
    assert isinstance(grid, WindowGrid)
    assert grid.t_start == 100
    # Covered span [100, 120): exactly 4 windows of 5 us, the last one holds t=119.
    assert grid.n_windows == 4
    assert grid.window_us == Fraction(5)
    assert grid.starts_us().tolist() == [100.0, 105.0, 110.0, 115.0]
    assert grid.index_of(t).tolist() == [0, 0, 1, 3]
    assert grid.time_range_us() == (100, Fraction(120))


def test_grid_drops_incomplete_last_window():
    t = np.array([0, 13], dtype=np.int64)  # span [0, 14)
    grid = window_grid(t, 5)
    assert grid.n_windows == 2
    assert grid.time_range_us() == (0, Fraction(10))
    assert window_grid(t, 7).n_windows == 2  # 14 / 7: the last window is complete
    assert window_grid(t, 15).n_windows == 0


def test_grid_explicit_start_and_end():
    t = np.array([10, 20, 30], dtype=np.int64)
    grid = window_grid(t, Fraction(5, 2), t_start=0, t_end=11)
    assert grid.t_start == 0
    assert grid.n_windows == 4  # 11 / 2.5 = 4.4
    assert grid.time_range_us() == (0, Fraction(10))
    assert grid.starts_us().tolist() == [0.0, 2.5, 5.0, 7.5]
    assert grid.index_of(np.array([0, 2, 3, 5, 9, 10])).tolist() == [0, 0, 1, 2, 3, 4]
    # Times before t_start give negative indices (callers filter them).
    assert grid.index_of(np.array([-1, -3])).tolist() == [-1, -2]


def test_grid_accepts_whole_float_and_numpy_times():
    grid = window_grid(np.array([], np.int64), 1, t_start=np.int64(3), t_end=8.0)
    assert (grid.t_start, grid.n_windows) == (3, 5)


def test_grid_empty_span_has_no_windows():
    grid = window_grid(np.array([], np.int64), 15.625, t_start=7, t_end=7)
    assert grid.n_windows == 0
    assert grid.starts_us().shape == (0,)
    assert grid.starts_us().dtype == np.float64


def test_grid_errors():
    empty = np.array([], dtype=np.int64)
    with pytest.raises(ValueError, match="t_start"):
        window_grid(empty, 1, t_end=10)
    with pytest.raises(ValueError, match="t_end"):
        window_grid(empty, 1, t_start=0)
    with pytest.raises(ValueError, match="before"):
        window_grid(empty, 1, t_start=10, t_end=9)
    with pytest.raises(ValueError, match="whole number"):
        window_grid(empty, 1, t_start=0.5, t_end=9)
    with pytest.raises(TypeError):
        window_grid(empty, 1, t_start="0", t_end=9)
    with pytest.raises(ValueError, match="positive"):
        window_grid(np.array([0, 1]), 0)


def test_index_of_overflow_is_an_error_not_a_wrong_answer():
    grid = WindowGrid(t_start=0, window_us=Fraction(1, 2**40), n_windows=1)
    with pytest.raises(ValueError, match="overflow"):
        grid.index_of(np.array([2**30], dtype=np.int64))


# --- drift ------------------------------------------------------------------------------

N_DRIFT = 10**6


def _exact_index(t: int, t_start: int, window: Fraction) -> int:
    return math.floor(Fraction(t - t_start) / window)


@pytest.mark.parametrize(
    "window,t_start",
    [
        (Fraction(125, 8), 0),
        (Fraction(125, 8), 1_587_452_593_350_000),  # a Brisbane-style Unix-us start
        (Fraction(125, 4), 12_345),
        (Fraction(1, 3), 0),
        (Fraction(1, 10), 987_654_321),
        (Fraction(1000, 7), -5),
    ],
    ids=["15.625us", "15.625us-unix-start", "31.25us", "1/3us", "0.1us", "1000/7us"],
)
def test_no_drift_after_a_million_windows(window, t_start):
    n = N_DRIFT + 10
    t_end_exact = t_start + n * window
    t_end = math.ceil(t_end_exact)
    grid = window_grid(np.array([], np.int64), window, t_start=t_start, t_end=t_end)
    assert grid.n_windows == math.floor((t_end - t_start) / window)
    assert grid.n_windows >= n

    ks = list(range(N_DRIFT - 5, N_DRIFT + 6)) + [0, 1, 7, 8, N_DRIFT // 2]
    probes = []
    for k in ks:
        boundary = t_start + k * window  # exact start of window k
        lo = math.floor(boundary)
        probes += [lo - 1, lo, lo + 1, math.ceil(boundary)]
    probes = [t for t in probes if t >= t_start]
    got = grid.index_of(np.array(probes, dtype=np.int64))
    expected = [_exact_index(t, t_start, window) for t in probes]
    assert got.tolist() == expected

    # With windows of at least 1 us, the first integer time at or after each boundary
    # belongs to that window and the one before it to the previous window (half-open
    # windows, no drift).
    for k in ks if window >= 1 else []:
        first = math.ceil(t_start + k * window)
        assert int(grid.index_of(np.array([first]))[0]) == k
        if k > 0:
            assert int(grid.index_of(np.array([first - 1]))[0]) == k - 1

    starts = grid.starts_us()
    assert starts.shape == (grid.n_windows,)
    for k in ks:
        exact = t_start + k * window
        error = abs(Fraction(float(starts[k])) - exact)
        # Float64 rounding of the final value only: at most one ulp, independent of k.
        assert error <= Fraction(float(np.spacing(abs(float(exact)))))
        if window.denominator in (1, 2, 4, 8) and abs(t_start) < 2**40:
            assert Fraction(float(starts[k])) == exact  # dyadic: exactly representable


def test_15_625_us_boundaries_every_8_windows_are_whole_microseconds():
    grid = window_grid(np.array([], np.int64), 15.625, t_start=0, t_end=15_625_000 + 200)
    ks = np.arange(N_DRIFT - 16, N_DRIFT + 9, 8)
    # Window k (k a multiple of 8) starts at exactly k * 125 / 8 us, an integer.
    boundaries = ks * 125 // 8
    assert (grid.index_of(boundaries) == ks).all()
    assert (grid.index_of(boundaries - 1) == ks - 1).all()
    assert (grid.starts_us()[ks] == boundaries.astype(np.float64)).all()
    assert grid.starts_us()[N_DRIFT] == 15_625_000.0


def test_window_grid_names_unsorted_timestamps():
    with pytest.raises(ValueError, match="not sorted"):
        window_grid(np.array([3, 1]), "1ms")
