"""The event container used everywhere in flash_jax.

An event stream is a 1-D numpy structured array of dtype :data:`EVENT_DTYPE`:

* ``t`` -- int64 timestamp in **microseconds**, sorted non-decreasing;
* ``x`` -- uint16 pixel column, ``0 <= x < width``;
* ``y`` -- uint16 pixel row, ``0 <= y < height``;
* ``p`` -- int8 polarity, ``1`` = ON (brightness increase), ``0`` = OFF.

Sensor sizes are always written ``(width, height)``, e.g. ``(346, 260)`` for
the DAVIS346. Readers, the simulator and the frame builders all speak this
container; :func:`make_events` builds one from separate arrays and validates
it, :func:`validate_events` checks an existing one, and :func:`events_between`
slices a time range in O(log n).
"""

from __future__ import annotations

import functools
from decimal import Decimal
from numbers import Rational

import numpy as np

# check_bool and check_int are imported from here by the readers: flash_jax.checks is their home
from .checks import check_bool, check_int, check_size
from .parallel import run_ranges, split_ranges, worker_count

__all__ = [
    "DAVIS346",
    "EVENT_DTYPE",
    "GUARANTEES",
    "check_sensor_size",
    "events_between",
    "make_events",
    "make_events_from_records",
    "time_bound_us",
    "validate_events",
]

#: Native sensor of the Brisbane-Event-VPR and QCR-Event-VPR cameras, (width, height).
DAVIS346: tuple[int, int] = (346, 260)

#: dtype of an event stream (see the module docstring for the field meanings).
EVENT_DTYPE = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])

_UINT16_MAX = np.iinfo(np.uint16).max
_INT64_MAX = np.iinfo(np.int64).max
_INT64_MIN = np.iinfo(np.int64).min


def check_sensor_size(sensor_size, *, name: str = "sensor_size") -> tuple[int, int]:
    """``(width, height)`` as two positive ints that fit uint16 coordinates.

    Raises:
      TypeError: not a pair, or an element that is not an integer (bools,
        floats such as ``346.7`` or ``346.0`` and strings are refused, not
        truncated).
      ValueError: non-positive or wider than 65536.
    """
    if (  # the common case, checked in O(1) without the general path below
        type(sensor_size) is tuple
        and len(sensor_size) == 2
        and type(sensor_size[0]) is int
        and type(sensor_size[1]) is int
        and 0 < sensor_size[0] <= _UINT16_MAX + 1
        and 0 < sensor_size[1] <= _UINT16_MAX + 1
    ):
        return sensor_size
    width, height = check_size(name, sensor_size)
    if not (width <= _UINT16_MAX + 1 and height <= _UINT16_MAX + 1):
        raise ValueError(f"{name} must fit uint16 coordinates (<= 65536), got {(width, height)}")
    return width, height


def _first(mask: np.ndarray) -> int:
    return int(np.argmax(mask))


def _as_integer_array(name: str, values) -> np.ndarray:
    """A 1-D integer (or whole-valued float) array, checked in O(n) without copies."""
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {arr.shape}")
    if arr.size == 0:
        if arr.dtype.kind in "iuf" or arr.dtype == object or arr.dtype.kind in "USV":
            return np.empty(0, np.int64)
    if arr.dtype.kind not in "iuf":
        raise TypeError(f"{name} must hold integers, got dtype {arr.dtype}")
    if arr.dtype.kind == "f":
        lo, hi = arr.min(), arr.max()
        if not (np.isfinite(lo) and np.isfinite(hi)):
            bad = _first(~np.isfinite(arr))
            raise ValueError(f"{name} holds a non-finite value at index {bad}: {arr[bad]}")
        if lo < -(2.0**63) or hi >= 2.0**63:
            raise ValueError(f"{name} overflows int64: values span [{lo}, {hi}]")
        whole = np.equal(np.floor(arr), arr)
        if not whole.all():
            bad = _first(~whole)
            raise ValueError(
                f"{name} must hold whole numbers, got {arr[bad]} at index {bad}"
                + (" (timestamps are integer microseconds)" if name == "t" else "")
            )
    elif arr.dtype == np.uint64 and arr.size and arr.max() > _INT64_MAX:
        raise ValueError(f"{name} overflows int64: max {arr.max()}")
    return arr


def _polarity(p) -> tuple[np.ndarray, bool]:
    """bool / 0,1 / -1,+1 polarities, checked in O(n) with min/max (no np.unique).

    Returns the array and whether it is the -1/+1 encoding (then ``p > 0`` is ON).
    """
    arr = np.asarray(p)
    if arr.ndim != 1:
        raise ValueError(f"p must be a 1-D array, got shape {arr.shape}")
    if arr.dtype == bool or arr.size == 0:
        return arr, False
    if arr.dtype.kind not in "iuf":
        raise TypeError(f"p must be bool, 0/1 or -1/+1, got dtype {arr.dtype}")
    lo, hi = arr.min(), arr.max()
    if lo >= 0 and hi <= 1:
        ok = True if arr.dtype.kind in "iu" else bool(((arr == 0) | (arr == 1)).all())
    elif lo == -1 and hi <= 1:
        ok = not (arr == 0).any()
        if ok and arr.dtype.kind == "f":
            ok = bool(((arr == -1) | (arr == 1)).all())
    else:
        ok = False
    if not ok:
        values = np.unique(arr)  # only on the error path
        raise ValueError(f"p must be bool, 0/1 or -1/+1, got values {values[:8].tolist()}")
    return arr, bool(lo < 0)


#: Events per block of the order check and of the record packing: the block's
#: temporaries (a bool mask, an int64 copy of strided ``t``) stay in the L2 cache.
_BLOCK = 1 << 14


#: Events per numpy call when a pass runs in several threads: they contend
#: for the GIL between numpy calls, so they gain most with long calls
#: (measured in ``experiments/results/reader_speed/notes.md``).
_THREAD_BLOCK = 4 * _BLOCK
#: Shortest range of events worth its own thread (shorter ones cost more to start
#: than they save).
_MIN_RANGE = 2 * _THREAD_BLOCK


def _over_ranges(fn, n: int) -> list:
    """``fn(lo, hi, block)`` over contiguous ranges of ``[0, n)`` on the available
    cores (:mod:`flash_jax.parallel`), ``block`` the events per numpy call."""
    if n < 2 * _MIN_RANGE:  # one range: no thread, no bookkeeping (readers call this per packet)
        return [fn(0, n, _BLOCK)]
    ranges = split_ranges(n, block=_THREAD_BLOCK, min_range=_MIN_RANGE, workers=worker_count())
    block = _BLOCK if len(ranges) == 1 else _THREAD_BLOCK
    return run_ranges(lambda lo, hi: fn(lo, hi, block), ranges)


def _first_decrease(t: np.ndarray) -> int | None:
    """Index ``i`` of the first ``t[i] < t[i-1]``, or None; exact for any int64 range.

    Compares neighbours instead of ``np.diff`` (which overflows int64 when
    the values span more than 2**63), block by block into one reused mask,
    over contiguous ranges on the available cores (each range also compares
    its first element with the previous range's last); the lowest index
    found wins, so the answer is that of one serial pass.
    """
    n = len(t)

    def part(lo, hi, block):
        bad = _first_decrease_in(t[lo : min(n, hi + 1)], block)
        return None if bad is None else lo + bad

    return next((bad for bad in _over_ranges(part, n) if bad is not None), None)


def _first_decrease_in(t: np.ndarray, block: int) -> int | None:
    """:func:`_first_decrease` in the calling thread, ``block`` elements per step.

    A strided ``t`` (the field of 13-byte records) is first copied block by
    block into a contiguous buffer: a contiguous comparison plus that copy
    is faster than comparing two strided views.
    """
    n = len(t)
    if n < 2:
        return None
    contiguous = t.strides[0] == t.itemsize
    step = 4 * block if contiguous else block  # a contiguous block needs no copy
    mask = np.empty(min(n, step), bool)
    buf = None if contiguous else np.empty(min(n, step + 1), t.dtype)
    for start in range(0, n - 1, step):
        stop = min(n, start + step + 1)
        seg = t[start:stop]
        if buf is not None:
            seg = buf[: stop - start]
            np.copyto(seg, t[start:stop])
        dec = mask[: stop - start - 1]
        np.less(seg[1:], seg[:-1], out=dec)
        if dec.any():
            return start + 1 + _first(dec)
    return None


def _check_coordinates(name, arr, limit, width, height):
    if arr.size and ((arr.dtype.kind != "u" and arr.min() < 0) or arr.max() >= limit):
        bad = _first((arr < 0) | (arr >= limit))
        raise ValueError(
            f"{name}[{bad}] = {arr[bad]} is outside the sensor "
            f"{width}x{height} (need 0 <= {name} < {limit})"
        )


def make_events(
    t, x, y, p, *, sensor_size=DAVIS346, sort: bool = False, out=None, t_offset: int = 0
) -> np.ndarray:
    """Build a validated event stream from separate arrays.

    Validation is O(n): min/max and one comparison per element per check (no
    ``np.unique``, no ``np.diff``), on the input columns; the only allocation
    of event size is the result itself, plus block temporaries of 2**14
    elements (2**16 per thread when the passes run in threads), and for
    ``sort=True`` on unsorted input one permutation. The columns are then
    interleaved into the 13-byte records block by block (four strided field
    writes per block, which stay in the cache; writing each whole column in
    turn is ~1.8x slower). The order check and the packing of long streams run
    over contiguous ranges on all the cores this process may use
    (:mod:`flash_jax.parallel`; numpy releases the GIL in these loops); the
    result is the same bit for bit as one serial pass.

    Args:
      t: timestamps in microseconds, shape ``(n,)``; any integer dtype, or
        floats holding whole numbers (within int64).
      x: pixel columns, shape ``(n,)``, ``0 <= x < width``.
      y: pixel rows, shape ``(n,)``, ``0 <= y < height``.
      p: polarities, shape ``(n,)``: bool, 0/1 or -1/+1 (``p > 0`` is ON).
      sensor_size: ``(width, height)`` of the sensor, two integers (bools and
        floats are refused, not truncated).
      sort: if True, unsorted timestamps are sorted (stable, so events with
        equal timestamps keep their order); if False they raise. Must be a bool.
      out: optional preallocated :data:`EVENT_DTYPE` array of shape ``(n,)``
        to write into (readers fill one result chunk by chunk this way);
        it is returned, sorted in place when ``sort`` needs it.
      t_offset: integer µs added to every timestamp while the records are
        written (e.g. DSEC's ``/t_offset`` to its uint32 relative ``t``):
        exact in int64, no int64 copy of ``t``; ``t`` must then have an
        integer dtype. Order is checked on ``t`` itself (adding a constant
        keeps it), error messages show ``t`` before the offset.

    Returns:
      A structured array of dtype :data:`EVENT_DTYPE`, shape ``(n,)``
      (``out`` when given).

    Raises:
      ValueError: unequal lengths, coordinates outside the sensor, negative
        coordinates, unsorted timestamps (naming the first offending index),
        values overflowing int64 (also ``t + t_offset``) or invalid polarity
        values.
      TypeError: non-numeric inputs, a non-integer sensor size or
        ``t_offset``, a non-bool ``sort``.
    """
    width, height = check_sensor_size(sensor_size)
    sort = check_bool("sort", sort)
    t_offset = check_int("t_offset", t_offset)
    if not _INT64_MIN <= t_offset <= _INT64_MAX:
        raise ValueError(f"t_offset must fit int64, got {t_offset}")
    t = _as_integer_array("t", t)
    x = _as_integer_array("x", x)
    y = _as_integer_array("y", y)
    p, signed = _polarity(p)
    lengths = {"t": len(t), "x": len(x), "y": len(y), "p": len(p)}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"event arrays must have equal lengths, got {lengths}")
    _check_coordinates("x", x, width, width, height)
    _check_coordinates("y", y, height, width, height)
    bad = _first_decrease(t)
    if bad is not None and not sort:
        t64 = t.astype(np.int64) if t.dtype.kind == "f" else t
        raise ValueError(
            f"timestamps are not sorted: t[{bad}] = {t64[bad]} < "
            f"t[{bad - 1}] = {t64[bad - 1]} (pass sort=True to sort them)"
        )
    if t.dtype == np.uint64 and t.size:
        top = t[-1] if bad is None else t.max()
        if top > _INT64_MAX:
            raise ValueError(f"t overflows int64: max {top}")
    if t_offset and t.size:
        if t.dtype.kind not in "iu":
            raise TypeError(f"t_offset needs integer timestamps, got dtype {t.dtype}")
        lo, hi = (t[0], t[-1]) if bad is None else (t.min(), t.max())
        if not (_INT64_MIN <= int(lo) + t_offset and int(hi) + t_offset <= _INT64_MAX):
            raise ValueError(
                f"t + t_offset overflows int64: t spans [{lo}, {hi}], t_offset = {t_offset}"
            )
    if out is None:
        events = np.empty(len(t), dtype=EVENT_DTYPE)
    elif not (isinstance(out, np.ndarray) and out.dtype == EVENT_DTYPE and out.shape == (len(t),)):
        raise TypeError(
            f"out must be an EVENT_DTYPE array of shape ({len(t)},), got "
            f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}"
        )
    else:
        events = out
    _over_ranges(functools.partial(_pack_records, events, t, x, y, p, signed, t_offset), len(t))
    if bad is not None:
        order = np.argsort(events["t"], kind="stable")
        if out is None:
            events = events[order]
        else:
            events[...] = events[order]
    return events


def _pack_records(events, t, x, y, p, signed, t_offset, lo, hi, block) -> None:
    """Write events ``lo:hi`` of the columns into the records, ``block`` at a time."""
    for start in range(lo, hi, block):
        stop = min(hi, start + block)
        rec = events[start:stop]
        rec["t"] = t[start:stop]
        if t_offset:
            rec["t"] += t_offset
        rec["x"] = x[start:stop]
        rec["y"] = y[start:stop]
        if signed:
            np.greater(p[start:stop], 0, out=rec["p"], casting="unsafe")
        else:
            rec["p"] = p[start:stop]


def _scan_records(records, *, p="p", order=True, coordinates=True, polarity=True):
    """The O(n) facts the checks of an EVENT_DTYPE-layout record array need.

    Args:
      records: 1-D structured array with :data:`EVENT_DTYPE`'s byte layout
        (13-byte records: 8-byte ``t`` at 0, uint16 ``x``/``y`` at 8/10,
        a polarity byte at 12; integer ``t`` of either sign, any stride).
      p: the name of the polarity field.
      order, coordinates, polarity: which facts to compute (each is one
        strided pass over its field).

    Returns:
      ``(first_decrease, x_max, y_max, p_max)``: the index of the first
      ``t[i] < t[i-1]`` or None (also None when not ``order``), the maxima
      of ``x`` and ``y`` (None when not ``coordinates`` or empty), the
      maximum of the polarity bytes read as uint8 (None when not
      ``polarity`` or empty). Contiguous ranges of the records are scanned on
      the available cores (:mod:`flash_jax.parallel`); the answers are those
      of one serial pass.
    """
    n = len(records)
    if n == 0 or not (order or coordinates or polarity):
        return None, None, None, None
    t = records["t"]

    def part(lo, hi, block):
        seg = records[lo:hi]
        bad = _first_decrease_in(t[lo : min(n, hi + 1)], block) if order else None
        return (
            None if bad is None else lo + bad,
            int(seg["x"].max()) if coordinates else None,
            int(seg["y"].max()) if coordinates else None,
            int(seg[p].view(np.uint8).max()) if polarity else None,
        )

    if n < 2 * _MIN_RANGE:  # one range, no thread (readers call this once per packet)
        return part(0, n, _BLOCK)
    parts = _over_ranges(part, n)
    bad = next((r[0] for r in parts if r[0] is not None), None)
    x_max, y_max, p_max = (
        None if parts[0][i] is None else max(r[i] for r in parts) for i in (1, 2, 3)
    )
    return bad, x_max, y_max, p_max


_VIEW_LAYOUT = {"t": 0, "x": 8, "y": 10}


@functools.lru_cache(maxsize=64)
def _has_event_layout(dt: np.dtype, p: str) -> bool:
    """Whether records of dtype ``dt`` (polarity field ``p``) have EVENT_DTYPE's bytes."""
    fields = dt.fields or {}
    return (
        dt.itemsize == EVENT_DTYPE.itemsize
        and all(k in fields and fields[k][1] == off for k, off in _VIEW_LAYOUT.items())
        and p in fields
        and fields[p][1] == 12
        and fields["t"][0] in (np.dtype("<i8"), np.dtype("<u8"))
        and fields["x"][0] == np.dtype("<u2")
        and fields["y"][0] == np.dtype("<u2")
        and fields[p][0] in (np.dtype(bool), np.dtype("i1"), np.dtype("u1"))
    )


#: Invariants a decoder may guarantee by contract (see make_events_from_records).
GUARANTEES = frozenset({"sorted", "in_sensor", "polarity"})


def make_events_from_records(
    records, *, sensor_size=DAVIS346, sort: bool = False, p="p", guaranteed=frozenset()
):
    """:func:`make_events` for one structured array of records, zero-copy when it can be.

    When ``records`` already has :data:`EVENT_DTYPE`'s byte layout (13-byte
    records: 8-byte integer ``t`` at offset 0, uint16 ``x``/``y`` at 8/10, a
    1-byte bool/int8/uint8 polarity at 12; what the ``aedat`` and ``faery``
    decoders yield) the validated result is a *view* of it: no copy, checks
    only (O(n): order of ``t``, max of ``x``/``y``, polarity 0/1, each one
    pass over the strided field). Any other layout goes through
    :func:`make_events` (one copy).

    Args:
      records: 1-D structured array with fields ``t``, ``x``, ``y`` and ``p``.
      sensor_size, sort: as :func:`make_events`.
      p: name of the polarity field (e.g. ``"on"``, ``"payload"``).
      guaranteed: invariants the decoder that produced ``records`` already
        guarantees, whose O(n) checks are then skipped (a subset of
        :data:`GUARANTEES`): ``"sorted"`` (``t`` non-decreasing),
        ``"in_sensor"`` (``x < width``, ``y < height`` for *this*
        ``sensor_size``), ``"polarity"`` (the polarity bytes are 0/1). Only
        for decoders whose contract says so and is tested (faery's
        EVT/DAT/ES decoders, see :mod:`flash_jax.readers.prophesee`); the
        O(1) checks (layout, ``t`` within int64) always run.

    Returns:
      An :data:`EVENT_DTYPE` array (a view of ``records`` in the zero-copy case).
    """
    width, height = check_sensor_size(sensor_size)
    sort = check_bool("sort", sort)
    guaranteed = frozenset(guaranteed)
    if not guaranteed <= GUARANTEES:
        raise ValueError(
            f"guaranteed must be a subset of {sorted(GUARANTEES)}, got {sorted(guaranteed)}"
        )
    if not (records.ndim == 1 and _has_event_layout(records.dtype, p)):
        return make_events(
            records["t"],
            records["x"],
            records["y"],
            records[p],
            sensor_size=(width, height),
            sort=sort,
        )
    t = records["t"]
    bad, x_max, y_max, p_max = _scan_records(
        records,
        p=p,
        order="sorted" not in guaranteed,
        coordinates="in_sensor" not in guaranteed,
        polarity="polarity" not in guaranteed,
    )
    if bad is not None and not sort:
        raise ValueError(
            f"timestamps are not sorted: t[{bad}] = {t[bad]} < t[{bad - 1}] = {t[bad - 1]} "
            "(pass sort=True to sort them)"
        )
    if t.dtype == np.uint64 and t.size:
        top = t[-1] if bad is None else t.max()
        if top > _INT64_MAX:
            raise ValueError(f"t overflows int64: max {top}")
    if x_max is not None and x_max >= width:
        _check_coordinates("x", records["x"], width, width, height)
    if y_max is not None and y_max >= height:
        _check_coordinates("y", records["y"], height, width, height)
    pol = records[p]
    # The polarity bytes as uint8 must be 0/1 (an int8 -1 reads as 255; a bool
    # byte other than 0/1 is refused here too and normalised by make_events).
    if p_max is not None and p_max > 1:
        return make_events(
            records["t"], records["x"], records["y"], pol, sensor_size=(width, height), sort=sort
        )
    events = records.view(EVENT_DTYPE)
    if bad is not None:
        events = events[np.argsort(events["t"], kind="stable")]
    return events


def validate_events(events, *, sensor_size=DAVIS346) -> np.ndarray:
    """Check that ``events`` is a valid event stream for ``sensor_size``.

    Args:
      events: structured array with fields ``t, x, y, p`` (extra fields are
        ignored; dtypes are converted to :data:`EVENT_DTYPE`).
      sensor_size: ``(width, height)``.

    Returns:
      The stream as an array of dtype :data:`EVENT_DTYPE` (the input itself
      when it already has that dtype).

    Raises:
      TypeError: not a structured array, or a field is missing.
      ValueError: as :func:`make_events`.
    """
    names = getattr(getattr(events, "dtype", None), "names", None)
    if names is None:
        raise TypeError(
            "events must be a numpy structured array with fields t, x, y, p "
            f"(see flash_jax.make_events), got {type(events).__name__}"
        )
    missing = [f for f in ("t", "x", "y", "p") if f not in names]
    if missing:
        raise TypeError(f"events lack the field(s) {missing}; they have {list(names)}")
    if events.ndim != 1:
        raise ValueError(f"events must be 1-D, got shape {events.shape}")
    width, height = check_sensor_size(sensor_size)
    if events.dtype == EVENT_DTYPE:
        if events.size:
            bad, x_max, y_max, p_max = _scan_records(events)
            if x_max >= width:
                _check_coordinates("x", events["x"], width, width, height)
            if y_max >= height:
                _check_coordinates("y", events["y"], height, width, height)
            if bad is not None:
                t = events["t"]
                raise ValueError(
                    f"timestamps are not sorted: t[{bad}] = {t[bad]} < t[{bad - 1}] = {t[bad - 1]}"
                )
            if p_max > 1:  # the bytes as uint8: an int8 -1 reads as 255
                raise ValueError("p must be 0 (OFF) or 1 (ON) in an EVENT_DTYPE stream")
        return events
    return make_events(
        events["t"], events["x"], events["y"], events["p"], sensor_size=(width, height)
    )


def events_between(events: np.ndarray, t0, t1) -> np.ndarray:
    """The events with ``t0 <= t < t1`` (a view, found by binary search).

    Args:
      events: a sorted event stream (:data:`EVENT_DTYPE`).
      t0: start time in microseconds (inclusive); ``None`` = from the start.
      t1: end time in microseconds (exclusive); ``None`` = to the end.

    Returns:
      A view of ``events``; O(log n), no mask over the stream. Fractional
      bounds are exact (see :func:`time_bound_us`).

    Raises:
      TypeError: ``events`` is not an event stream, or a bound is not a number.
      ValueError: a bound is NaN or infinite.
    """
    names = getattr(getattr(events, "dtype", None), "names", None)
    if names is None or "t" not in names:
        raise TypeError(
            "events must be an event stream (structured array with a 't' field, see "
            f"flash_jax.make_events), got {type(events).__name__}"
        )
    t0 = time_bound_us("t0", t0)
    t1 = time_bound_us("t1", t1)
    t = events["t"]
    lo = 0 if t0 is None else int(np.searchsorted(t, t0, side="left"))
    hi = len(t) if t1 is None else int(np.searchsorted(t, t1, side="left"))
    return events[lo : max(lo, hi)]


def time_bound_us(name: str, bound) -> int | None:
    """A time bound in µs as the exact integer bound for integer timestamps.

    The rule of every time range in flash_jax (``events_between``, every
    reader's and :func:`flash_jax.iter_events`' ``t_range_us``): keep
    ``t0 <= t < t1`` compared with the **exact** value of each bound. For
    integer ``t`` that is ``t >= ceil(t0)`` and ``t < ceil(t1)``, so a
    fractional bound is rounded up, never truncated (an event at 950 µs is
    dropped by ``t0 = 950.7`` and kept by ``t1 = 950.7``). The ceiling is
    computed from the bound's exact binary or decimal value
    (``as_integer_ratio``), not through a float: a ``numpy.longdouble`` or
    ``Decimal`` keeps its digits beyond 2**53, and a float is taken as the
    number it is (``1e15 + 0.7`` is already ``1000000000000000.75`` before
    flash_jax sees it). Bounds beyond any int64 timestamp (``1e30``,
    ``Decimal("1e999999")``) keep everything or nothing, as they should.

    Args:
      name: the argument's name, for error messages.
      bound: an int, numpy integer, finite float / numpy floating,
        :class:`fractions.Fraction` (any ``numbers.Rational``), finite
        :class:`decimal.Decimal`, or None.

    Returns:
      ``None`` or a Python int (``ceil(bound)``; magnitudes beyond 2**64 are
      clamped to ``±2**64``, which every int64 timestamp compares the same
      way against).

    Raises:
      TypeError: a bool, string, complex or other non-number.
      ValueError: NaN or infinite.
    """
    if bound is None:
        return None
    if isinstance(bound, bool | np.bool_):
        raise TypeError(f"{name} must be a number of microseconds or None, got {bound!r}")
    if isinstance(bound, int | np.integer):
        return int(bound)
    if isinstance(bound, float | np.floating | Decimal):
        finite = bound.is_finite() if isinstance(bound, Decimal) else bool(np.isfinite(bound))
        if not finite:
            raise ValueError(f"{name} must be a finite number of microseconds, got {bound!r}")
        if isinstance(bound, Decimal) and bound.adjusted() > _BOUND_DIGITS:
            return _BOUND_CLAMP if bound > 0 else -_BOUND_CLAMP  # no 10**huge integer
        if isinstance(bound, Decimal) and bound.adjusted() < -_BOUND_DIGITS:
            return 1 if bound > 0 else 0  # 0 < |bound| < 1
        num, den = bound.as_integer_ratio()
    elif isinstance(bound, Rational):
        num, den = bound.numerator, bound.denominator
    else:
        raise TypeError(f"{name} must be a number of microseconds or None, got {bound!r}")
    return max(-_BOUND_CLAMP, min(_BOUND_CLAMP, -(-int(num) // int(den))))


#: Decimal exponents beyond which a time bound is clamped (2**64 < 10**20).
_BOUND_DIGITS = 20
#: |bound| clamp: beyond every int64 timestamp on both sides.
_BOUND_CLAMP = 2**64
