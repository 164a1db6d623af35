"""Tests for flash_jax.frames: binary, count and packed frames.

Every builder is compared with a plain Python loop over the events
(:func:`reference_counts`), which applies the definitions of windows (half-open
``[t0 + i w, t0 + (i+1) w)``) and frames with ``Fraction`` window arithmetic and
integer downsampling.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

import flash_jax.frames as frames_module
from flash_jax.bits import pack_frames
from flash_jax.events import EVENT_DTYPE, make_events
from flash_jax.frames import (
    DEFAULT_FRAME_SIZE,
    binary_frames,
    count_frames,
    frame_pixel_index,
    packed_frames,
)
from flash_jax.windows import as_window_us

# No "explain" phase: it imports libcst, whose DeprecationWarning trips filterwarnings=error.
PHASES = [Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink]
DAVIS = (346, 260)


# --- independent references -------------------------------------------------------------


def reference_counts(events, window, *, sensor_size, frame_size, t_start=None, t_end=None):
    """Per-window per-pixel event counts and exact window starts, one event at a time."""
    window = Fraction(window)
    (sw, sh), (fw, fh) = sensor_size, frame_size
    ts = [int(t) for t in events["t"]]
    if t_start is None:
        t_start = ts[0]
    if t_end is None:
        t_end = ts[-1] + 1
    n = math.floor(Fraction(t_end - t_start) / window)
    counts = np.zeros((n, fh, fw), dtype=np.int64)
    for t, x, y in zip(ts, events["x"].tolist(), events["y"].tolist(), strict=True):
        k = math.floor(Fraction(t - t_start) / window)
        if 0 <= k < n:
            counts[k, (y * fh) // sh, (x * fw) // sw] += 1
    starts = [t_start + k * window for k in range(n)]
    return counts, starts


def reference_pack(binary: np.ndarray) -> np.ndarray:
    """Pack with weights 2**j (pixel k -> bit k % 32 of word k // 32), not via packbits."""
    n, h, w = binary.shape
    words = math.ceil(h * w / 32)
    flat = np.zeros((n, words * 32), dtype=np.uint64)
    flat[:, : h * w] = binary.reshape(n, h * w)
    weights = np.left_shift(np.uint64(1), np.arange(32, dtype=np.uint64))
    return (flat.reshape(n, words, 32) * weights).sum(axis=2, dtype=np.uint64).astype(np.uint32)


def assert_starts(starts_us: np.ndarray, exact: list[Fraction]):
    assert starts_us.dtype == np.float64
    assert starts_us.shape == (len(exact),)
    for got, want in zip(starts_us.tolist(), exact, strict=True):
        # Only the final float64 rounding is allowed (exact for dyadic windows).
        assert abs(Fraction(got) - want) <= Fraction(float(np.spacing(abs(float(want)))))
        dyadic = want.denominator & (want.denominator - 1) == 0
        if dyadic and abs(want.numerator) < 2**53:  # exactly representable in float64
            assert Fraction(got) == want


def random_events(seed, n, t_span, sensor_size, *, t0=0, polarity="mixed"):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(t0, t0 + t_span, n))
    x = rng.integers(0, sensor_size[0], n)
    y = rng.integers(0, sensor_size[1], n)
    p = {"mixed": rng.integers(0, 2, n), "on": np.ones(n, int), "off": np.zeros(n, int)}[polarity]
    return make_events(t, x, y, p, sensor_size=sensor_size)


def build_all(events, window, **kw):
    b, b_starts = binary_frames(events, window, **kw)
    c, c_starts = count_frames(events, window, dtype=np.uint32, **kw)
    pk, p_starts = packed_frames(events, window, **kw)
    np.testing.assert_array_equal(b_starts, c_starts)
    np.testing.assert_array_equal(b_starts, p_starts)
    return b, c, pk, b_starts


# --- builders == Python loop on random streams -----------------------------------------

CASES = {
    "davis-1ms": dict(seed=0, n=300, span=5_000, window=1000, sensor=DAVIS, frame=(86, 65)),
    "davis-0.125ms-string": dict(
        seed=1, n=400, span=1_300, window="0.125ms", sensor=DAVIS, frame=(86, 65)
    ),
    "davis-15.625us": dict(seed=2, n=250, span=420, window=15.625, sensor=DAVIS, frame=(86, 65)),
    "small-7us-cut-both-ends": dict(
        seed=3, n=120, span=100, window=7, sensor=(13, 7), frame=(5, 3), t_start=9, t_end=90
    ),
    "start-before-first-event": dict(
        seed=4,
        n=80,
        span=60,
        t0=1_000,
        window=4,
        sensor=(10, 10),
        frame=(3, 7),
        t_start=980,
        t_end=1_070,
    ),
    "identity-2.5us": dict(
        seed=5, n=150, span=40, window=Fraction(5, 2), sensor=(6, 4), frame=(6, 4)
    ),
    "window-10/3us-many-ties": dict(
        seed=6, n=300, span=30, window=Fraction(10, 3), sensor=(9, 9), frame=(4, 4)
    ),
    "frame-1x1": dict(seed=7, n=60, span=50, window=3, sensor=(20, 11), frame=(1, 1)),
    "unix-time-start": dict(
        seed=8,
        n=200,
        span=800,
        t0=1_587_452_593_350_000,
        window=15.625,
        sensor=(32, 24),
        frame=(8, 6),
    ),
    "davis-dense-1us": dict(seed=9, n=3000, span=20, window=1, sensor=DAVIS, frame=(86, 65)),
}


@pytest.mark.parametrize("case", list(CASES.values()), ids=list(CASES))
def test_builders_match_python_loop(case):
    events = random_events(
        case["seed"], case["n"], case["span"], case["sensor"], t0=case.get("t0", 0)
    )
    kw = dict(
        sensor_size=case["sensor"],
        frame_size=case["frame"],
        t_start=case.get("t_start"),
        t_end=case.get("t_end"),
    )
    window = as_window_us(case["window"])  # the parsing itself is tested in test_windows
    counts, starts = reference_counts(events, window, **kw)
    assert counts.shape[0] > 0 and counts.sum() > 0  # the case is not vacuous

    b, c, pk, starts_us = build_all(events, case["window"], **kw)
    fw, fh = case["frame"]
    assert b.dtype == np.bool_ and b.shape == (len(starts), fh, fw)
    assert c.dtype == np.uint32 and c.shape == b.shape
    np.testing.assert_array_equal(c, counts)
    np.testing.assert_array_equal(b, counts > 0)
    np.testing.assert_array_equal(c > 0, b)
    assert pk.dtype == np.uint32
    np.testing.assert_array_equal(pk, pack_frames(b))
    np.testing.assert_array_equal(pk, reference_pack(counts > 0))
    assert_starts(starts_us, starts)

    c16, _ = count_frames(events, case["window"], **kw)
    assert c16.dtype == np.uint16  # the default
    np.testing.assert_array_equal(c16, counts)


@st.composite
def frame_cases(draw):
    sw = draw(st.integers(1, 12))
    sh = draw(st.integers(1, 12))
    fw = draw(st.integers(1, sw))
    fh = draw(st.integers(1, sh))
    n = draw(st.integers(1, 40))
    ts = sorted(draw(st.lists(st.integers(0, 60), min_size=n, max_size=n)))
    xs = draw(st.lists(st.integers(0, sw - 1), min_size=n, max_size=n))
    ys = draw(st.lists(st.integers(0, sh - 1), min_size=n, max_size=n))
    window = Fraction(draw(st.integers(1, 40)), draw(st.sampled_from([1, 2, 3, 8])))
    t_start = draw(st.one_of(st.none(), st.integers(-10, 30)))
    t_end = draw(st.one_of(st.none(), st.integers(31, 80)))
    events = make_events(ts, xs, ys, np.ones(n, int), sensor_size=(sw, sh))
    return (
        events,
        window,
        dict(sensor_size=(sw, sh), frame_size=(fw, fh), t_start=t_start, t_end=t_end),
    )


@settings(max_examples=40, deadline=None, phases=PHASES)
@given(frame_cases())
def test_builders_match_python_loop_property(case):
    events, window, kw = case
    if kw["t_start"] is not None and kw["t_end"] is None and kw["t_start"] > events["t"][-1]:
        kw["t_end"] = kw["t_start"]  # default end (last event + 1) would precede the start
    counts, starts = reference_counts(events, window, **kw)
    b, c, pk, starts_us = build_all(events, window, **kw)
    np.testing.assert_array_equal(c, counts)
    np.testing.assert_array_equal(b, counts > 0)
    np.testing.assert_array_equal(pk, reference_pack(counts > 0))
    assert_starts(starts_us, starts)


def test_packed_in_several_blocks_equals_one_block(monkeypatch):
    events = random_events(11, 500, 400, DAVIS)
    b, _ = binary_frames(events, 15.625)
    one_block, _ = packed_frames(events, 15.625)
    hw = 86 * 65
    monkeypatch.setattr(frames_module, "_BLOCK_PIXELS", 3 * hw)  # 3 windows per block
    blocks, _ = packed_frames(events, 15.625)
    assert b.shape[0] > 6 and b.shape[0] % 3 != 0  # several blocks, a ragged last one
    np.testing.assert_array_equal(blocks, one_block)
    np.testing.assert_array_equal(blocks, pack_frames(b))


# --- edge cases -------------------------------------------------------------------------


def empty_stream():
    return make_events([], [], [], [])


def test_empty_stream_with_span_gives_zero_frames():
    b, c, pk, starts = build_all(empty_stream(), 10, t_start=0, t_end=35)
    assert b.shape == (3, 65, 86) and not b.any()
    assert c.shape == (3, 65, 86) and not c.any()
    assert pk.shape == (3, 175) and not pk.any()
    assert starts.tolist() == [0.0, 10.0, 20.0]


@pytest.mark.parametrize("t_end", [0, 9], ids=["t_end-eq-t_start", "shorter-than-a-window"])
def test_no_windows_gives_shape_zero(t_end):
    b, c, pk, starts = build_all(empty_stream(), 10, t_start=0, t_end=t_end)
    assert b.shape == (0, 65, 86)
    assert c.shape == (0, 65, 86)
    assert pk.shape == (0, 175)
    assert starts.shape == (0,)
    c8, _ = count_frames(empty_stream(), 10, t_start=0, t_end=t_end, dtype=np.uint8)
    assert c8.shape == (0, 65, 86) and c8.dtype == np.uint8


def test_events_but_no_complete_window_gives_shape_zero():
    events = make_events([5, 6, 7], [0, 1, 2], [0, 0, 0], [1, 1, 1])  # span [5, 8)
    b, c, pk, starts = build_all(events, 10)
    assert b.shape == (0, 65, 86) and c.shape == (0, 65, 86) and pk.shape == (0, 175)


def test_empty_stream_needs_explicit_span():
    for builder in (binary_frames, count_frames, packed_frames):
        with pytest.raises(ValueError, match="t_start"):
            builder(empty_stream(), 10)


def test_one_event():
    events = make_events([42], [100], [50], [1])
    fy, fx = 50 * 65 // 260, 100 * 86 // 346
    b, c, pk, starts = build_all(events, 1)  # default span [42, 43): one window
    assert b.shape == (1, 65, 86)
    assert b.sum() == 1 and b[0, fy, fx]
    assert c.sum() == 1 and c[0, fy, fx] == 1
    k = fy * 86 + fx
    assert pk[0, k // 32] == np.uint32(1 << (k % 32)) and np.count_nonzero(pk) == 1
    assert starts.tolist() == [42.0]

    b, c, pk, starts = build_all(events, 10, t_start=40, t_end=60)
    assert b.shape == (2, 65, 86) and b[0, fy, fx] and b.sum() == 1 and not b[1].any()
    assert starts.tolist() == [40.0, 50.0]


@pytest.mark.parametrize("polarity", ["on", "off"])
def test_single_polarity_gives_same_frames_as_mixed(polarity):
    mixed = random_events(21, 400, 3000, DAVIS, polarity="mixed")
    single = random_events(21, 400, 3000, DAVIS, polarity=polarity)
    assert (single["p"] == (1 if polarity == "on" else 0)).all()
    np.testing.assert_array_equal(single["t"], mixed["t"])
    for out_single, out_mixed in zip(build_all(single, 250), build_all(mixed, 250), strict=True):
        np.testing.assert_array_equal(out_single, out_mixed)
    counts, _ = reference_counts(single, 250, sensor_size=DAVIS, frame_size=(86, 65))
    np.testing.assert_array_equal(build_all(single, 250)[1], counts)


def test_events_on_window_boundaries_go_to_the_later_window():
    t_start, delta = 100, 10
    # t = t_start + k*delta opens window k; t_start + k*delta - 1 closes window k-1.
    ts = [100, 109, 110, 119, 120, 129, 130, 139]
    expected_window = [0, 0, 1, 1, 2, 2, 3, 3]
    events = make_events(ts, np.arange(8), np.zeros(8, int), np.ones(8, int), sensor_size=(8, 1))
    b, c, _, starts = build_all(
        events, delta, sensor_size=(8, 1), frame_size=(8, 1), t_start=t_start, t_end=140
    )
    assert b.shape == (4, 1, 8)
    for i, k in enumerate(expected_window):
        assert c[k, 0, i] == 1
        assert c[:, 0, i].sum() == 1
    assert starts.tolist() == [100.0, 110.0, 120.0, 130.0]


def test_15_625_us_windows_with_integer_timestamps():
    window = Fraction(125, 8)
    ts = [0, 15, 16, 31, 32, 46, 47, 62, 63, 124, 125, 140]
    # Window k is [k*15.625, (k+1)*15.625): computed here from the definition.
    expected_window = [math.floor(Fraction(t) / window) for t in ts]
    assert expected_window == [0, 0, 1, 1, 2, 2, 3, 3, 4, 7, 8, 8]
    n = len(ts)
    events = make_events(ts, np.arange(n), np.zeros(n, int), np.ones(n, int), sensor_size=(n, 1))
    # Span [0, 141): 141 / 15.625 = 9.02 -> 9 complete windows.
    b, c, pk, starts = build_all(events, 15.625, sensor_size=(n, 1), frame_size=(n, 1))
    assert b.shape == (9, 1, n)
    for i, k in enumerate(expected_window):
        assert c[k, 0, i] == 1 and c[:, 0, i].sum() == 1
    assert starts.tolist() == [k * 15.625 for k in range(9)]
    np.testing.assert_array_equal(pk, reference_pack(c > 0))


def test_15_625_us_windows_do_not_drift_in_frames():
    # Events just before and at the start of windows around index 10^6 (tiny frames).
    window = Fraction(125, 8)
    ks = [999_999, 1_000_000, 1_000_001, 1_000_003]
    ts = []
    for k in ks:
        first = math.ceil(k * window)
        ts += [first - 1, first]
    ts = sorted(ts)
    n = len(ts)
    events = make_events(
        ts, np.arange(n) % 2, np.zeros(n, int), np.ones(n, int), sensor_size=(2, 1)
    )
    c, starts = count_frames(
        events,
        15.625,
        sensor_size=(2, 1),
        frame_size=(2, 1),
        t_start=0,
        t_end=math.ceil(1_000_010 * window),
    )
    assert c.shape == (1_000_010, 1, 2)
    for t in ts:
        k = math.floor(Fraction(t) / window)
        assert c[k].sum() >= 1
    assert int(c.sum()) == n
    expected = np.zeros(c.shape[0], dtype=np.int64)
    for t in ts:
        expected[math.floor(Fraction(t) / window)] += 1
    np.testing.assert_array_equal(c.sum(axis=(1, 2)), expected)
    assert starts[1_000_000] == 15_625_000.0
    assert starts[999_999] == float(999_999 * window)


def test_downsampling_corners_inside_the_frame():
    assert DEFAULT_FRAME_SIZE == (86, 65)
    assert int(frame_pixel_index(0, 0)) == 0
    corner = int(frame_pixel_index(345, 259))
    assert corner == 64 * 86 + 85  # (y', x') = (64, 85): the last pixel of 86x65
    assert 0 <= corner < 86 * 65
    events = make_events([0, 0], [0, 345], [0, 259], [1, 0])
    b, _ = binary_frames(events, 1)
    assert b.shape == (1, 65, 86)
    assert b[0, 0, 0] and b[0, 64, 85] and b.sum() == 2


def test_every_sensor_pixel_lands_in_exactly_one_frame_pixel():
    sw, sh = DAVIS
    fw, fh = 86, 65
    ys, xs = np.divmod(np.arange(sw * sh), sw)
    flat = frame_pixel_index(xs, ys)
    assert flat.shape == (sw * sh,)
    assert flat.min() >= 0 and flat.max() < fw * fh
    # Independent per-axis block sizes: how many sensor columns/rows map to each.
    col_block = [sum(1 for x in range(sw) if x * fw // sw == xf) for xf in range(fw)]
    row_block = [sum(1 for y in range(sh) if y * fh // sh == yf) for yf in range(fh)]
    assert sum(col_block) == sw and sum(row_block) == sh and min(col_block + row_block) >= 1
    expected_sizes = np.outer(row_block, col_block)

    sizes = np.bincount(flat, minlength=fw * fh).reshape(fh, fw)
    np.testing.assert_array_equal(sizes, expected_sizes)

    # Through the frame builders: one event on every sensor pixel, all in one window.
    events = make_events(np.zeros(sw * sh, int), xs, ys, np.ones(sw * sh, int))
    b, c, pk, _ = build_all(events, 1)
    assert b.all()
    np.testing.assert_array_equal(c[0], expected_sizes)
    assert int(c.sum()) == sw * sh


def test_frame_size_equal_to_sensor_is_identity():
    events = random_events(31, 200, 50, DAVIS)
    b, c, _, _ = build_all(events, 1000, frame_size=DAVIS)  # span [t0, t0 + 50): no window
    assert b.shape == (0, 260, 346) and c.shape == (0, 260, 346)
    b, c, _, _ = build_all(events, 10, frame_size=DAVIS)
    assert b.shape == (5, 260, 346)
    expected = np.zeros((5, 260, 346), dtype=np.int64)
    t0 = int(events["t"][0])
    for t, x, y in zip(events["t"], events["x"], events["y"], strict=True):
        expected[(int(t) - t0) // 10, y, x] += 1
    np.testing.assert_array_equal(c, expected)
    np.testing.assert_array_equal(b, expected > 0)
    assert int(frame_pixel_index(345, 259, frame_size=DAVIS)) == 259 * 346 + 345


@pytest.mark.parametrize(
    "frame", [(347, 260), (86, 261), (400, 300)], ids=["wider", "taller", "both"]
)
def test_frame_larger_than_sensor_rejected(frame):
    events = random_events(41, 10, 100, DAVIS)
    for builder in (binary_frames, count_frames, packed_frames):
        with pytest.raises(ValueError, match="larger than the sensor"):
            builder(events, 10, frame_size=frame)


def test_empty_windows_are_kept_as_zero_frames():
    events = make_events([0, 1, 35, 39], [0, 1, 2, 3], [0, 0, 0, 0], [1, 0, 1, 0])
    b, c, pk, starts = build_all(events, 10)  # span [0, 40): 4 windows
    assert b.shape == (4, 65, 86)
    assert b[0].sum() == 1  # x = 0 and 1 share frame pixel (0, 0)
    assert c[0, 0, 0] == 2
    assert not b[1].any() and not b[2].any()
    assert not pk[1].any() and not pk[2].any()
    assert c[3].sum() == 2
    assert starts.tolist() == [0.0, 10.0, 20.0, 30.0]


def test_incomplete_last_window_dropped():
    ts = np.arange(26)  # span [0, 26): windows [0, 10) and [10, 20); [20, 26) is dropped
    events = make_events(ts, ts % 346, np.zeros(26, int), np.ones(26, int))
    b, c, pk, starts = build_all(events, 10)
    assert b.shape == (2, 65, 86) and pk.shape == (2, 175)
    assert int(c.sum()) == 20  # the events at t >= 20 are in no frame
    assert starts.tolist() == [0.0, 10.0]


def test_events_before_t_start_and_after_t_end_ignored():
    events = make_events([0, 5, 10, 15, 20], [0, 10, 20, 30, 40], [0] * 5, [1] * 5)
    c, starts = count_frames(events, 5, t_start=5, t_end=15)
    assert c.shape[0] == 2 and int(c.sum()) == 2
    assert c[0, 0, 10 * 86 // 346] == 1 and c[1, 0, 20 * 86 // 346] == 1
    assert starts.tolist() == [5.0, 10.0]


@pytest.mark.parametrize(
    "n_events,dtype,expected",
    [
        (256, np.uint8, 255),
        (300, np.uint8, 255),
        (255, np.uint8, 255),
        (254, np.uint8, 254),
        (256, np.uint16, 256),
        (70_000, np.uint16, 65_535),
        (70_000, np.uint32, 70_000),
    ],
    ids=[
        "256-uint8",
        "300-uint8",
        "255-uint8",
        "254-uint8",
        "256-uint16",
        "70000-uint16",
        "70000-uint32",
    ],
)
def test_count_saturation(n_events, dtype, expected):
    t = np.zeros(n_events + 3, dtype=np.int64)
    x = np.zeros(n_events + 3, dtype=np.int64)
    x[-3:] = 345  # three events in another pixel, unaffected by the saturation
    events = make_events(t, x, np.zeros_like(x), np.ones_like(x))
    c, _ = count_frames(events, 1, dtype=dtype)
    assert c.dtype == np.dtype(dtype)
    assert int(c[0, 0, 0]) == expected
    assert int(c[0, 0, 85]) == 3
    assert int(c.sum()) == expected + 3
    b, _ = binary_frames(events, 1)
    np.testing.assert_array_equal(c > 0, b)


@pytest.mark.parametrize(
    "dtype", [np.int16, np.int64, np.float32, bool, np.uint64], ids=lambda d: np.dtype(d).name
)
def test_count_dtype_must_be_small_unsigned(dtype):
    events = random_events(51, 10, 100, DAVIS)
    with pytest.raises(TypeError, match="uint8, uint16 or uint32"):
        count_frames(events, 10, dtype=dtype)


def test_builders_validate_events():
    unsorted = np.zeros(3, dtype=EVENT_DTYPE)
    unsorted["t"] = [0, 2, 1]
    outside = make_events([0, 1], [0, 400], [0, 0], [1, 1], sensor_size=(500, 260))
    for builder in (binary_frames, count_frames, packed_frames):
        with pytest.raises(ValueError, match="sorted"):
            builder(unsorted, 1)
        with pytest.raises(ValueError, match="outside the sensor"):
            builder(outside, 1)
        with pytest.raises(TypeError):
            builder(np.zeros((3, 4)), 1)
        with pytest.raises(ValueError):
            builder(outside, 0, sensor_size=(500, 260))


@pytest.mark.parametrize("builder", [binary_frames, count_frames, packed_frames])
def test_windows_subset_equals_rows_of_the_full_stack(builder):
    rng = np.random.default_rng(7)
    n = 5000
    ev = make_events(
        np.sort(rng.integers(0, 20_000, n)),
        rng.integers(0, 346, n),
        rng.integers(0, 260, n),
        rng.integers(0, 2, n),
    )
    full, starts = builder(ev, "15.625us")
    sel = np.array([0, 1, 7, 500, len(full) - 1])
    part, part_starts = builder(ev, "15.625us", windows=sel)
    np.testing.assert_array_equal(part, full[sel])
    np.testing.assert_array_equal(part_starts, starts[sel])
    empty, empty_starts = builder(ev, "15.625us", windows=np.array([], dtype=np.int64))
    assert len(empty) == 0 and len(empty_starts) == 0
    for bad in ([3, 2], [0, len(full)], [-1, 2], [1, 1]):
        with pytest.raises(ValueError, match="strictly increasing"):
            builder(ev, "15.625us", windows=np.array(bad))
    with pytest.raises(TypeError, match="window indices"):
        builder(ev, "15.625us", windows=np.array([0.5]))
