"""Tests for flash_jax.events: the validated event container and time slicing."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from flash_jax.events import DAVIS346, EVENT_DTYPE, events_between, make_events, validate_events

# No "explain" phase: it imports libcst, whose DeprecationWarning trips filterwarnings=error.
PHASES = [Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink]


def test_container_dtype_is_the_documented_one():
    assert EVENT_DTYPE.names == ("t", "x", "y", "p")
    assert EVENT_DTYPE["t"] == np.dtype(np.int64)
    assert EVENT_DTYPE["x"] == np.dtype(np.uint16)
    assert EVENT_DTYPE["y"] == np.dtype(np.uint16)
    assert EVENT_DTYPE["p"] == np.dtype(np.int8)
    assert DAVIS346 == (346, 260)


def test_make_events_keeps_values():
    t = [0, 5, 5, 9]
    x = [0, 345, 10, 3]
    y = [259, 0, 7, 3]
    p = [1, 0, 0, 1]
    ev = make_events(t, x, y, p)
    assert ev.dtype == EVENT_DTYPE and ev.shape == (4,)
    assert ev["t"].tolist() == t
    assert ev["x"].tolist() == x
    assert ev["y"].tolist() == y
    assert ev["p"].tolist() == p


def test_make_events_empty():
    ev = make_events([], [], [], [])
    assert ev.dtype == EVENT_DTYPE and ev.shape == (0,)
    ev = make_events(np.array([], np.int64), np.array([], np.uint16), np.array([], np.uint16), [])
    assert ev.shape == (0,)


@pytest.mark.parametrize(
    "lengths",
    [(3, 2, 3, 3), (3, 3, 4, 3), (3, 3, 3, 1), (0, 1, 1, 1)],
    ids=["x-short", "y-long", "p-short", "t-empty"],
)
def test_unequal_lengths_rejected(lengths):
    nt, nx, ny, np_ = lengths
    with pytest.raises(ValueError, match="equal lengths"):
        make_events(np.arange(nt), np.zeros(nx, int), np.zeros(ny, int), np.ones(np_, int))


@pytest.mark.parametrize(
    "field,value,sensor",
    [
        ("x", 346, DAVIS346),
        ("y", 260, DAVIS346),
        ("x", -1, DAVIS346),
        ("y", -5, DAVIS346),
        ("x", 70000, DAVIS346),
        ("x", 4, (4, 3)),
        ("y", 3, (4, 3)),
    ],
    ids=[
        "x-eq-width",
        "y-eq-height",
        "x-negative",
        "y-negative",
        "x-beyond-uint16",
        "x-small",
        "y-small",
    ],
)
def test_coordinates_outside_sensor_rejected(field, value, sensor):
    coords = {"x": [0, 1, 2], "y": [0, 1, 2]}
    coords[field][1] = value
    with pytest.raises(ValueError, match=rf"{field}\[1\] = {value}"):
        make_events([0, 1, 2], coords["x"], coords["y"], [0, 1, 0], sensor_size=sensor)


def test_coordinates_on_the_last_pixel_accepted():
    ev = make_events([0, 1], [345, 0], [259, 0], [1, 1])
    assert ev["x"].tolist() == [345, 0] and ev["y"].tolist() == [259, 0]
    ev = make_events([0], [3], [2], [0], sensor_size=(4, 3))
    assert ev["x"][0] == 3 and ev["y"][0] == 2


@pytest.mark.parametrize(
    "t,first_bad",
    [([0, 2, 1], 2), ([5, 4, 3, 2], 1), ([0, 1, 1, 7, 8, 3, 2], 5), ([10, 10, 9], 2)],
    ids=["last", "second", "middle", "after-tie"],
)
def test_unsorted_timestamps_name_first_offending_index(t, first_bad):
    n = len(t)
    with pytest.raises(ValueError) as err:
        make_events(t, np.zeros(n, int), np.zeros(n, int), np.ones(n, int))
    message = str(err.value)
    assert f"t[{first_bad}] = {t[first_bad]}" in message
    assert "sort=True" in message
    # No other index is blamed.
    assert re.findall(r"t\[(\d+)\] =", message)[0] == str(first_bad)


def test_equal_timestamps_are_sorted():
    ev = make_events([3, 3, 3], [0, 1, 2], [0, 0, 0], [1, 0, 1])
    assert ev["t"].tolist() == [3, 3, 3]


def test_sort_true_sorts_stably():
    rng = np.random.default_rng(7)
    n = 500
    t = rng.integers(0, 20, n)  # many ties
    x = np.arange(n) % 346
    y = (np.arange(n) // 346) % 260
    p = rng.integers(0, 2, n)
    ev = make_events(t, x, y, p, sort=True)
    order = sorted(range(n), key=lambda i: (t[i], i))  # independent stable sort
    assert ev["t"].tolist() == [int(t[i]) for i in order]
    assert ev["x"].tolist() == [int(x[i]) for i in order]
    assert ev["y"].tolist() == [int(y[i]) for i in order]
    assert ev["p"].tolist() == [int(p[i]) for i in order]


def test_sort_true_on_sorted_input_is_identity():
    ev = make_events([1, 2, 3], [3, 2, 1], [0, 0, 0], [0, 1, 0], sort=True)
    assert ev["x"].tolist() == [3, 2, 1]


@pytest.mark.parametrize(
    "p,expected",
    [
        (np.array([True, False, True]), [1, 0, 1]),
        ([0, 1, 1], [0, 1, 1]),
        ([-1, 1, -1], [0, 1, 0]),
        (np.array([-1, -1, -1], np.int8), [0, 0, 0]),
        (np.array([1, 1, 1], np.uint8), [1, 1, 1]),
        (np.array([0.0, 1.0, 0.0]), [0, 1, 0]),
        (np.array([-1.0, 1.0, 1.0]), [0, 1, 1]),
    ],
    ids=["bool", "0-1", "pm1", "all-minus-1-int8", "all-on-uint8", "float-0-1", "float-pm1"],
)
def test_polarity_encodings_accepted(p, expected):
    ev = make_events([0, 1, 2], [0, 0, 0], [0, 0, 0], p)
    assert ev["p"].dtype == np.int8
    assert ev["p"].tolist() == expected


@pytest.mark.parametrize(
    "p,error",
    [
        ([0, 2, 1], ValueError),
        ([-1, 0, 1], ValueError),
        ([-1, 0, 0], ValueError),
        ([0.5, 1, 0], ValueError),
        ([np.nan, 1, 0], ValueError),
        (["on", "off", "on"], TypeError),
        (np.zeros((3, 1), int), ValueError),
    ],
    ids=["value-2", "mixed-three-values", "minus1-and-0", "half", "nan", "strings", "2-D"],
)
def test_polarity_other_values_rejected(p, error):
    with pytest.raises(error):
        make_events([0, 1, 2], [0, 0, 0], [0, 0, 0], p)


def test_float_timestamps_whole_numbers_accepted():
    ev = make_events(np.array([1.0, 2.0, 1e12]), [0, 0, 0], [0, 0, 0], [0, 1, 0])
    assert ev["t"].tolist() == [1, 2, 10**12]


@pytest.mark.parametrize(
    "t,bad_index",
    [([0.0, 1.5, 2.0], 1), ([0.25, 1.0, 2.0], 0), ([0.0, 1.0, 2.000001], 2)],
    ids=["middle", "first", "tiny-fraction"],
)
def test_float_timestamps_with_fractions_rejected(t, bad_index):
    with pytest.raises(ValueError, match=rf"index {bad_index}"):
        make_events(np.array(t), [0, 0, 0], [0, 0, 0], [0, 1, 0])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
def test_non_finite_timestamps_rejected(bad):
    with pytest.raises(ValueError, match="non-finite"):
        make_events(np.array([0.0, bad]), [0, 0], [0, 0], [0, 1])


def test_float_coordinates_with_fractions_rejected():
    with pytest.raises(ValueError, match="whole numbers"):
        make_events([0, 1], np.array([0.0, 1.5]), [0, 0], [0, 1])


@pytest.mark.parametrize(
    "field",
    ["t", "x", "y"],
)
@pytest.mark.parametrize(
    "value",
    [
        np.array(["a", "b"]),
        np.array([True, False]),
        np.array([1 + 1j, 2j]),
        np.array([1, 2], dtype=object),
    ],
    ids=["strings", "bool", "complex", "object"],
)
def test_wrong_types_rejected(field, value):
    arrays = {"t": [0, 1], "x": [0, 1], "y": [0, 1]}
    arrays[field] = value
    with pytest.raises(TypeError, match=field):
        make_events(arrays["t"], arrays["x"], arrays["y"], [0, 1])


def test_non_1d_arrays_rejected():
    with pytest.raises(ValueError, match="1-D"):
        make_events(np.zeros((2, 2), int), [0, 0], [0, 0], [0, 0])


@pytest.mark.parametrize(
    "sensor,error",
    [
        ((0, 10), ValueError),
        ((10, -1), ValueError),
        ((10,), TypeError),
        ("346x260", TypeError),
        (None, TypeError),
    ],
    ids=["zero-width", "negative-height", "one-value", "string", "none"],
)
def test_bad_sensor_size_rejected(sensor, error):
    with pytest.raises(error):
        make_events([0], [0], [0], [0], sensor_size=sensor)


# --- validate_events --------------------------------------------------------------------


def test_validate_returns_valid_stream_itself():
    ev = make_events([0, 1], [1, 2], [3, 4], [0, 1])
    assert validate_events(ev) is ev


def test_validate_converts_other_structured_dtypes():
    other = np.zeros(
        3, dtype=[("t", "<f8"), ("x", "<i4"), ("y", "<i4"), ("p", "<i2"), ("extra", "<f4")]
    )
    other["t"] = [0, 1, 2]
    other["x"] = [0, 345, 7]
    other["y"] = [259, 0, 7]
    other["p"] = [-1, 1, -1]
    ev = validate_events(other)
    assert ev.dtype == EVENT_DTYPE
    assert ev["t"].tolist() == [0, 1, 2]
    assert ev["x"].tolist() == [0, 345, 7]
    assert ev["p"].tolist() == [0, 1, 0]


@pytest.mark.parametrize("missing", ["t", "x", "y", "p"])
def test_validate_names_missing_field(missing):
    fields = [(name, "<i8") for name in ("t", "x", "y", "p") if name != missing]
    arr = np.zeros(2, dtype=fields)
    with pytest.raises(TypeError, match=rf"'{missing}'"):
        validate_events(arr)


@pytest.mark.parametrize(
    "value",
    [np.zeros((4, 4), np.int64), [(0, 0, 0, 1)], None, {"t": [0], "x": [0], "y": [0], "p": [0]}],
    ids=["plain-array", "list", "none", "dict"],
)
def test_validate_rejects_non_structured(value):
    with pytest.raises(TypeError, match="structured"):
        validate_events(value)


def test_validate_rejects_out_of_sensor_and_unsorted():
    ev = make_events([0, 1, 2], [0, 5, 9], [0, 1, 2], [0, 1, 0], sensor_size=(10, 10))
    with pytest.raises(ValueError, match=r"x\[2\] = 9"):
        validate_events(ev, sensor_size=(9, 10))
    with pytest.raises(ValueError, match=r"y\[2\] = 2"):
        validate_events(ev, sensor_size=(10, 2))
    broken = ev.copy()
    broken["t"] = [0, 2, 1]
    with pytest.raises(ValueError, match=r"t\[2\] = 1"):
        validate_events(broken, sensor_size=(10, 10))
    broken = ev.copy()
    broken["p"][1] = -1
    with pytest.raises(ValueError, match="p must be"):
        validate_events(broken, sensor_size=(10, 10))


def test_validate_rejects_2d_structured():
    ev = np.zeros((2, 2), dtype=EVENT_DTYPE)
    with pytest.raises(ValueError, match="1-D"):
        validate_events(ev)


def test_validate_empty_stream():
    ev = np.zeros(0, dtype=EVENT_DTYPE)
    assert validate_events(ev).shape == (0,)


# --- events_between ---------------------------------------------------------------------


def mask_reference(events, t0, t1):
    t = events["t"]
    keep = np.ones(len(t), dtype=bool)
    if t0 is not None:
        keep &= t >= t0
    if t1 is not None:
        keep &= t < t1
    return events[keep]


@st.composite
def streams_and_ranges(draw):
    n = draw(st.integers(0, 40))
    ts = sorted(draw(st.lists(st.integers(-50, 50), min_size=n, max_size=n)))
    xs = draw(st.lists(st.integers(0, 345), min_size=n, max_size=n))
    ys = draw(st.lists(st.integers(0, 259), min_size=n, max_size=n))
    ps = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    bound = st.one_of(st.none(), st.integers(-60, 60))
    return make_events(ts, xs, ys, ps), draw(bound), draw(bound)


@settings(max_examples=150, deadline=None, phases=PHASES)
@given(streams_and_ranges())
def test_events_between_matches_mask(case):
    events, t0, t1 = case
    got = events_between(events, t0, t1)
    expected = mask_reference(events, t0, t1)
    assert got.dtype == EVENT_DTYPE
    np.testing.assert_array_equal(got, expected)


def test_events_between_is_a_view():
    ev = make_events(np.arange(10), np.zeros(10, int), np.zeros(10, int), np.ones(10, int))
    part = events_between(ev, 3, 7)
    assert part["t"].tolist() == [3, 4, 5, 6]
    assert np.shares_memory(part, ev)


def test_events_between_edge_cases():
    ev = make_events([1, 2, 2, 5], [0, 1, 2, 3], [0, 0, 0, 0], [1, 1, 0, 0])
    assert events_between(ev, 6, 3).shape == (0,)  # t0 > t1
    assert events_between(ev, 2, 2).shape == (0,)  # empty range
    assert events_between(ev, 2, 3)["x"].tolist() == [1, 2]  # both ties included
    assert events_between(ev, 0, 5)["t"].tolist() == [1, 2, 2]  # t1 exclusive
    assert events_between(ev, 5, None)["t"].tolist() == [5]
    assert events_between(ev, None, None).shape == (4,)
    empty = make_events([], [], [], [])
    assert events_between(empty, 0, 10).shape == (0,)
    assert events_between(empty, None, None).dtype == EVENT_DTYPE


def test_events_between_rejects_non_streams_and_bad_bounds():
    ev = make_events([1, 2], [0, 0], [0, 0], [1, 0])
    with pytest.raises(TypeError, match="event stream"):
        events_between([1, 2, 3], 0, 1)
    with pytest.raises(TypeError, match="t0"):
        events_between(ev, "a", 1)


# --- issue 15: values that used to be truncated or misreported -------------------------------


@pytest.mark.parametrize(
    "sensor, error",
    [
        ((346.7, 260), TypeError),
        ((346.0, 260), TypeError),
        ((True, 260), TypeError),
        ((346, False), TypeError),
        (("346", 260), TypeError),
        ("346x260", TypeError),
        ((np.float64(346), 260), TypeError),
    ],
)
def test_non_integer_sensor_sizes_are_refused_not_truncated(sensor, error):
    with pytest.raises(error, match="sensor_size"):
        make_events([0], [0], [0], [1], sensor_size=sensor)


def test_numpy_integer_sensor_size_is_accepted():
    ev = make_events([0], [345], [259], [1], sensor_size=np.array([346, 260]))
    assert ev["x"].tolist() == [345]


def test_sorted_stream_spanning_more_than_int64_range_is_sorted():
    # np.diff overflows here (2**63 + 5 wraps negative): the old check called this unsorted.
    t = [-(2**62) - 5, 2**62]
    ev = make_events(t, [0, 1], [0, 1], [0, 1])
    assert ev["t"].tolist() == t
    with pytest.raises(ValueError, match=r"t\[1\] = -4611686018427387909"):
        make_events(t[::-1], [0, 1], [0, 1], [0, 1])
    assert validate_events(ev) is ev


@pytest.mark.parametrize("sort", [1, 0, "yes", None, np.int64(1)])
def test_sort_must_be_a_bool(sort):
    with pytest.raises(TypeError, match="sort"):
        make_events([0], [0], [0], [1], sort=sort)


def test_float_timestamps_beyond_int64_rejected():
    with pytest.raises(ValueError, match="overflows int64"):
        make_events([0.0, 2.0**63], [0, 0], [0, 0], [0, 1])


@settings(max_examples=200, deadline=None, phases=PHASES)
@given(
    st.lists(st.integers(-(2**63), 2**63 - 1), min_size=2, max_size=30),
    st.booleans(),
)
def test_sortedness_check_matches_python_for_any_int64(values, presort):
    """Property: unsorted is reported exactly when Python finds a decrease (any int64 span)."""
    if presort:
        values = sorted(values)
    n = len(values)
    t = np.array(values, dtype=np.int64)
    decreases = [i for i in range(1, n) if values[i] < values[i - 1]]
    if decreases:
        with pytest.raises(ValueError, match=rf"t\[{decreases[0]}\] = "):
            make_events(t, np.zeros(n), np.zeros(n), np.ones(n))
        ev = make_events(t, np.zeros(n), np.zeros(n), np.ones(n), sort=True)
        assert ev["t"].tolist() == sorted(values)
    else:
        assert make_events(t, np.zeros(n), np.zeros(n), np.ones(n))["t"].tolist() == values


@settings(max_examples=100, deadline=None, phases=PHASES)
@given(
    st.one_of(
        st.booleans(),
        st.text(max_size=3),
        st.floats(allow_nan=False).filter(lambda v: v != int(v) if abs(v) < 1e300 else True),
    ),
    st.integers(1, 5000),
)
def test_sensor_size_property_non_integers_never_accepted(bad, good):
    for size in ((bad, good), (good, bad)):
        with pytest.raises(TypeError, match="sensor_size"):
            make_events([], [], [], [], sensor_size=size)


@pytest.mark.parametrize("bound", [float("nan"), float("inf")])
def test_events_between_rejects_non_finite_bounds(bound):
    ev = make_events([0, 1, 2], [0, 0, 0], [0, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="t0"):
        events_between(ev, bound, None)


@settings(max_examples=150, deadline=None, phases=PHASES)
@given(
    st.lists(st.integers(0, 50), max_size=30).map(sorted),
    st.floats(-5, 60, allow_nan=False),
    st.floats(-5, 60, allow_nan=False),
)
def test_events_between_fractional_bounds_are_exact(ts, t0, t1):
    """Property: fractional bounds keep exactly the events with t0 <= t < t1 (real numbers)."""
    from fractions import Fraction

    n = len(ts)
    ev = make_events(ts, np.zeros(n), np.zeros(n), np.ones(n))
    got = events_between(ev, t0, t1)["t"].tolist()
    want = [t for t in ts if Fraction(t0) <= t < Fraction(t1)]
    assert got == want


def test_make_events_allocates_little_beyond_its_result():
    """Validation is O(n) with no temporary copy of the events (tracemalloc traces numpy)."""
    import tracemalloc

    n = 400_000
    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(0, 10**9, n))
    x = rng.integers(0, 346, n).astype(np.uint16)
    y = rng.integers(0, 260, n).astype(np.uint16)
    p = rng.integers(0, 2, n).astype(np.int8)
    tracemalloc.start()
    try:
        ev = make_events(t, x, y, p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # The result (13 B/event) plus masks of at most 2**20 booleans and small scalars.
    assert peak <= ev.nbytes + (1 << 20) + 65536, (peak, ev.nbytes)


def test_records_with_the_container_layout_are_validated_in_place():
    from flash_jax.events import make_events_from_records

    rec = np.zeros(5, [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("on", "?")])
    rec["t"] = [1, 2, 2, 5, 9]
    rec["x"] = [0, 345, 3, 4, 5]
    rec["on"] = [True, False, True, True, False]
    ev = make_events_from_records(rec, p="on")
    assert ev.dtype == EVENT_DTYPE and np.shares_memory(ev, rec)
    assert ev["t"].tolist() == [1, 2, 2, 5, 9] and ev["p"].tolist() == [1, 0, 1, 1, 0]
    with pytest.raises(ValueError, match=r"x\[1\] = 345 is outside the sensor 300x260"):
        make_events_from_records(rec, p="on", sensor_size=(300, 260))
    rec["t"][3] = 2**63  # beyond int64 though sorted as uint64
    rec["t"][4] = 2**63 + 1
    with pytest.raises(ValueError, match="overflows int64"):
        make_events_from_records(rec, p="on")
    rec["t"] = [5, 1, 2, 3, 4]
    with pytest.raises(ValueError, match=r"t\[1\] = 1 < t\[0\] = 5"):
        make_events_from_records(rec, p="on")
    assert make_events_from_records(rec, p="on", sort=True)["t"].tolist() == [1, 2, 3, 4, 5]
    other = np.zeros(2, [("x", "<i4"), ("y", "<i4"), ("t", "<f8"), ("p", "<i2")])
    other["t"] = [1.0, 2.0]
    other["p"] = [-1, 1]
    got = make_events_from_records(other)
    assert not np.shares_memory(got, other) and got["p"].tolist() == [0, 1]


def test_make_events_out_is_filled_and_checked():
    out = np.zeros(4, EVENT_DTYPE)
    got = make_events([3, 1, 2, 2], [0, 1, 2, 3], [0, 0, 0, 0], [1, 0, 1, 0], sort=True, out=out)
    assert got is out
    assert out["t"].tolist() == [1, 2, 2, 3] and out["x"].tolist() == [1, 2, 3, 0]
    with pytest.raises(TypeError, match=r"out must be an EVENT_DTYPE array of shape \(2,\)"):
        make_events([0, 1], [0, 0], [0, 0], [0, 1], out=np.zeros(3, EVENT_DTYPE))
    with pytest.raises(TypeError, match="out must be"):
        make_events([0, 1], [0, 0], [0, 0], [0, 1], out=np.zeros(2, np.int64))


def _naive_first_decrease(values):
    return next((i for i in range(1, len(values)) if values[i] < values[i - 1]), None)


@pytest.mark.parametrize("n", [2, 2**14, 2**14 + 1, 2**14 + 2, 3 * 2**14 + 5])
@pytest.mark.parametrize("where", ["none", "first", "block_edge", "last"])
def test_order_check_on_records_and_columns_across_blocks(n, where):
    """The blocked order check (strided records copied per block, contiguous columns
    compared in place) names the same first decrease as Python, at block edges too."""
    from flash_jax.events import make_events_from_records

    t = np.arange(n, dtype=np.int64) * 3
    bad = {"none": None, "first": 1, "block_edge": min(n - 1, 2**14), "last": n - 1}[where]
    if bad is not None:
        t[bad] = t[bad - 1] - 1
        t[bad + 1 :] = t[bad + 1 :] - 10  # keeps the rest sorted after the dip only locally
    expected = _naive_first_decrease(t.tolist())
    rec = np.zeros(n, EVENT_DTYPE)
    rec["t"] = t
    zeros = np.zeros(n, np.uint16)
    if expected is None:
        assert make_events_from_records(rec)["t"].tolist() == t.tolist()
        assert make_events(t, zeros, zeros, zeros)["t"].tolist() == t.tolist()
    else:
        pattern = rf"t\[{expected}\] = {t[expected]} < t\[{expected - 1}\]"
        with pytest.raises(ValueError, match=pattern):
            make_events_from_records(rec)
        with pytest.raises(ValueError, match=pattern):
            make_events(t, zeros, zeros, zeros)
        with pytest.raises(ValueError, match=pattern):
            validate_events(rec)


@pytest.mark.parametrize("n", [0, 1, 5, 2**14 - 1, 2**14, 2**14 + 3, 40_000])
def test_blocked_record_packing_equals_field_by_field(n):
    """make_events writes the records block by block: the same bytes as whole-field writes."""
    rng = np.random.default_rng(n)
    t = np.sort(rng.integers(-(2**62), 2**62, n))
    x = rng.integers(0, 346, n)
    y = rng.integers(0, 260, n)
    p = rng.choice([-1, 1], n)
    ref = np.zeros(n, EVENT_DTYPE)
    ref["t"], ref["x"], ref["y"], ref["p"] = t, x, y, p > 0
    np.testing.assert_array_equal(make_events(t, x, y, p), ref)
    out = np.zeros(n, EVENT_DTYPE)
    assert make_events(t, x, y, p > 0, out=out) is out
    np.testing.assert_array_equal(out, ref)


def test_t_offset_is_added_exactly_while_packing():
    t = np.array([0, 5, 2**32 - 1], np.uint32)  # DSEC: relative uint32 µs + /t_offset
    offset = 2**62 + 7
    ev = make_events(t, [0, 1, 2], [0, 0, 0], [1, 0, 1], t_offset=offset)
    assert ev["t"].tolist() == [offset, offset + 5, offset + 2**32 - 1]
    n = 2**14 + 10  # across a block edge
    ev = make_events(np.arange(n), np.zeros(n), np.zeros(n), np.ones(n), t_offset=-3)
    assert ev["t"].tolist() == list(range(-3, n - 3))
    top = make_events(t, [0, 1, 2], [0, 0, 0], [1, 0, 1], t_offset=2**63 - 2**32)["t"][-1]
    assert top == 2**63 - 1  # the largest offset that fits
    overflow = r"t \+ t_offset overflows int64: t spans \[0, 4294967295\]"
    with pytest.raises(ValueError, match=overflow):
        make_events(t, [0, 1, 2], [0, 0, 0], [1, 0, 1], t_offset=2**63 - 2**32 + 1)
    with pytest.raises(ValueError, match="t_offset must fit int64"):
        make_events([0], [0], [0], [1], t_offset=2**63)
    with pytest.raises(TypeError, match="t_offset needs integer timestamps"):
        make_events([0.0, 1.0], [0, 0], [0, 0], [1, 1], t_offset=5)
    with pytest.raises(TypeError, match="t_offset must be an integer"):
        make_events([0], [0], [0], [1], t_offset=1.0)
    # Unsorted input: the message shows t before the offset; sort=True sorts then offsets.
    with pytest.raises(ValueError, match=r"t\[1\] = 1 < t\[0\] = 4"):
        make_events([4, 1], [0, 0], [0, 0], [1, 1], t_offset=100)
    assert make_events([4, 1], [0, 0], [0, 0], [1, 0], sort=True, t_offset=100)["t"].tolist() == [
        101,
        104,
    ]
    assert len(make_events([], [], [], [], t_offset=2**62)) == 0


def test_records_guaranteed_skips_only_the_named_checks():
    from flash_jax.events import GUARANTEES, make_events_from_records

    rec = np.zeros(3, [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("on", "?")])
    rec["t"] = [1, 2, 3]
    rec["x"] = [0, 400, 1]
    with pytest.raises(ValueError, match=r"x\[1\] = 400 is outside"):
        make_events_from_records(rec, p="on", guaranteed={"sorted", "polarity"})
    # A caller that guarantees in_sensor gets no O(n) coordinate check (its contract).
    assert make_events_from_records(rec, p="on", guaranteed={"in_sensor"})["x"][1] == 400
    rec["x"][1] = 2
    rec["t"] = [3, 1, 2]
    with pytest.raises(ValueError, match="not sorted"):
        make_events_from_records(rec, p="on", guaranteed={"in_sensor", "polarity"})
    rec["t"] = [1, 2**63, 2**63 + 1]  # the O(1) int64 check always runs
    with pytest.raises(ValueError, match="overflows int64"):
        make_events_from_records(rec, p="on", guaranteed=GUARANTEES)
    with pytest.raises(ValueError, match="guaranteed must be a subset"):
        make_events_from_records(rec, p="on", guaranteed={"everything"})


def test_record_polarity_bytes_other_than_0_1_are_normalised_or_refused():
    from flash_jax.events import make_events_from_records

    rec = np.zeros(4, [("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])
    rec["t"] = [0, 1, 2, 3]
    raw = rec.view(np.uint8).reshape(4, 13)
    raw[:, 12] = [0, 1, 2, 1]
    as_bool = rec.view([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "?")])
    got = make_events_from_records(as_bool)  # bool byte 2 is True: copied as 1, not kept as 2
    assert got["p"].tolist() == [0, 1, 1, 1] and not np.shares_memory(got, rec)
    with pytest.raises(ValueError, match=r"p must be bool, 0/1 or -1/\+1, got values \[0, 1, 2\]"):
        make_events_from_records(rec)
    signed = rec.view([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
    raw[:, 12] = [255, 1, 255, 1]  # int8 -1/+1
    assert make_events_from_records(signed)["p"].tolist() == [0, 1, 0, 1]
    with pytest.raises(ValueError, match="p must be 0 \\(OFF\\) or 1 \\(ON\\)"):
        validate_events(signed.view(EVENT_DTYPE))


@pytest.fixture
def four_threads(monkeypatch):
    """The O(n) passes split over 4 threads whatever this machine has."""
    import flash_jax.events as events_module

    monkeypatch.setattr(events_module, "worker_count", lambda: 4)


def _stream(n, seed):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(-(2**40), 2**40, n))
    return t, rng.integers(0, 346, n), rng.integers(0, 260, n), rng.integers(0, 2, n)


N_THREADED = 600_000  # four ranges of >= 2**17 events (the shortest range worth a thread)


def test_threaded_packing_and_checks_equal_one_serial_pass(four_threads):
    from flash_jax.events import make_events_from_records

    t, x, y, p = _stream(N_THREADED, 1)
    ref = np.zeros(N_THREADED, EVENT_DTYPE)
    ref["t"], ref["x"], ref["y"], ref["p"] = t + 11, x, y, p
    ev = make_events(t, x, y, np.where(p == 1, 1, -1), t_offset=11)
    np.testing.assert_array_equal(ev, ref)
    assert validate_events(ref) is ref
    assert np.shares_memory(make_events_from_records(ref), ref)
    odd = ref[::2]  # strided records: the checks read any stride
    np.testing.assert_array_equal(make_events_from_records(odd), ref[::2])


@pytest.mark.parametrize("where", [1, 2**17 + 1, -1] + [k * 2**16 for k in range(1, 10)])
def test_threaded_order_checks_name_the_first_decrease(four_threads, where):
    """Decreases on and next to every candidate range bound (multiples of 2**16), and
    a second later one: the first is named, as a serial Python scan finds it."""
    from flash_jax.events import make_events_from_records

    t, x, y, p = _stream(N_THREADED, 2)
    bad = where % N_THREADED
    t[bad] = t[bad - 1] - 5
    t[-3] = t[-4] - 1  # a later decrease too
    expected = int(np.flatnonzero(t[1:] < t[:-1])[0]) + 1
    assert expected == min(bad, N_THREADED - 3)
    pattern = rf"t\[{expected}\] = {t[expected]} < t\[{expected - 1}\] = {t[expected - 1]}"
    rec = np.zeros(N_THREADED, EVENT_DTYPE)
    rec["t"], rec["x"], rec["y"], rec["p"] = t, x, y, p
    for call in (
        lambda: make_events(t, x, y, p),
        lambda: make_events_from_records(rec),
        lambda: validate_events(rec),
    ):
        with pytest.raises(ValueError, match=pattern):
            call()
    order = np.argsort(t, kind="stable")
    np.testing.assert_array_equal(make_events(t, x, y, p, sort=True), rec[order])


@pytest.mark.parametrize("field", ["x", "y", "p"])
def test_threaded_record_checks_find_values_in_any_range(four_threads, field):
    from flash_jax.events import make_events_from_records

    t, x, y, p = _stream(N_THREADED, 3)
    rec = np.zeros(N_THREADED, [("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])
    rec["t"], rec["x"], rec["y"], rec["p"] = t, x, y, p
    first = N_THREADED - 2**16 - 7  # in the last range
    rec[field][[first, N_THREADED - 1]] = {"x": 346, "y": 260, "p": 2}[field]
    if field == "p":
        with pytest.raises(
            ValueError, match=r"p must be bool, 0/1 or -1/\+1, got values \[0, 1, 2\]"
        ):
            make_events_from_records(rec)
        with pytest.raises(ValueError, match="p must be 0 \\(OFF\\) or 1 \\(ON\\)"):
            validate_events(rec.view(EVENT_DTYPE))
        return
    limit = {"x": 346, "y": 260}[field]
    pattern = rf"{field}\[{first}\] = {limit} is outside the sensor 346x260"
    with pytest.raises(ValueError, match=pattern):
        make_events_from_records(rec)
    with pytest.raises(ValueError, match=pattern):
        validate_events(rec.view(EVENT_DTYPE))
    assert len(make_events_from_records(rec, sensor_size=(347, 261))) == N_THREADED
