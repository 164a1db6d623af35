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

import numpy as np

__all__ = [
    "DAVIS346",
    "EVENT_DTYPE",
    "events_between",
    "make_events",
    "validate_events",
]

#: Native sensor of the Brisbane-Event-VPR and QCR-Event-VPR cameras, (width, height).
DAVIS346: tuple[int, int] = (346, 260)

#: dtype of an event stream (see the module docstring for the field meanings).
EVENT_DTYPE = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])

_UINT16_MAX = np.iinfo(np.uint16).max


def check_sensor_size(sensor_size) -> tuple[int, int]:
    """``(width, height)`` as ints; TypeError/ValueError unless a pair fitting uint16."""
    try:
        width, height = (int(v) for v in sensor_size)
    except (TypeError, ValueError):
        raise TypeError(
            f"sensor_size must be a pair (width, height) of integers, got {sensor_size!r}"
        ) from None
    if not (0 < width <= _UINT16_MAX + 1 and 0 < height <= _UINT16_MAX + 1):
        raise ValueError(
            f"sensor_size must be positive and fit uint16 coordinates, got {(width, height)}"
        )
    return width, height


def _as_integer_array(name: str, values) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {arr.shape}")
    if arr.dtype == bool or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        if arr.size == 0:
            return arr.astype(np.int64)
        raise TypeError(f"{name} must hold integers, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            bad = int(np.flatnonzero(~np.isfinite(arr))[0])
            raise ValueError(f"{name} holds a non-finite value at index {bad}: {arr[bad]}")
        if not np.all(arr == np.round(arr)):
            bad = int(np.flatnonzero(arr != np.round(arr))[0])
            raise ValueError(
                f"{name} must hold whole numbers, got {arr[bad]} at index {bad}"
                + (" (timestamps are integer microseconds)" if name == "t" else "")
            )
        if np.any(np.abs(arr) > 2**62):
            raise ValueError(f"{name} overflows int64")
    return arr


def _polarity(p) -> np.ndarray:
    arr = np.asarray(p)
    if arr.ndim != 1:
        raise ValueError(f"p must be a 1-D array, got shape {arr.shape}")
    if arr.dtype == bool:
        return arr.astype(np.int8)
    if arr.size == 0:
        return arr.astype(np.int8)
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"p must be bool, 0/1 or -1/+1, got dtype {arr.dtype}")
    values = np.unique(arr)
    allowed_01 = np.isin(values, [0, 1]).all()
    allowed_pm = np.isin(values, [-1, 1]).all()
    if not (allowed_01 or allowed_pm):
        raise ValueError(f"p must be bool, 0/1 or -1/+1, got values {values[:8].tolist()}")
    return (arr > 0).astype(np.int8)


def make_events(t, x, y, p, *, sensor_size=DAVIS346, sort: bool = False) -> np.ndarray:
    """Build a validated event stream from separate arrays.

    Args:
      t: timestamps in microseconds, shape ``(n,)``; any integer dtype, or
        floats holding whole numbers.
      x: pixel columns, shape ``(n,)``, ``0 <= x < width``.
      y: pixel rows, shape ``(n,)``, ``0 <= y < height``.
      p: polarities, shape ``(n,)``: bool, 0/1 or -1/+1 (``p > 0`` is ON).
      sensor_size: ``(width, height)`` of the sensor.
      sort: if True, unsorted timestamps are sorted (stable, so events with
        equal timestamps keep their order); if False they raise.

    Returns:
      A structured array of dtype :data:`EVENT_DTYPE`, shape ``(n,)``.

    Raises:
      ValueError: unequal lengths, coordinates outside the sensor, negative
        coordinates, unsorted timestamps (naming the first offending index)
        or invalid polarity values.
      TypeError: non-numeric inputs.
    """
    width, height = check_sensor_size(sensor_size)
    t = _as_integer_array("t", t)
    x = _as_integer_array("x", x)
    y = _as_integer_array("y", y)
    p = _polarity(p)
    lengths = {"t": len(t), "x": len(x), "y": len(y), "p": len(p)}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"event arrays must have equal lengths, got {lengths}")
    for name, arr, limit in (("x", x, width), ("y", y, height)):
        if arr.size and (arr.min() < 0 or arr.max() >= limit):
            bad = int(np.flatnonzero((arr < 0) | (arr >= limit))[0])
            raise ValueError(
                f"{name}[{bad}] = {arr[bad]} is outside the sensor "
                f"{width}x{height} (need 0 <= {name} < {limit})"
            )
    if t.dtype == np.uint64 and t.size and t.max() > np.iinfo(np.int64).max:
        raise ValueError("t overflows int64 microseconds")
    events = np.empty(len(t), dtype=EVENT_DTYPE)
    events["t"] = t
    events["x"] = x
    events["y"] = y
    events["p"] = p
    if events.size > 1:
        decreasing = np.flatnonzero(np.diff(events["t"]) < 0)
        if decreasing.size:
            if not sort:
                i = int(decreasing[0]) + 1
                raise ValueError(
                    f"timestamps are not sorted: t[{i}] = {events['t'][i]} < "
                    f"t[{i - 1}] = {events['t'][i - 1]} (pass sort=True to sort them)"
                )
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
            for name, limit in (("x", width), ("y", height)):
                arr = events[name]
                if arr.max() >= limit:
                    bad = int(np.flatnonzero(arr >= limit)[0])
                    raise ValueError(
                        f"{name}[{bad}] = {arr[bad]} is outside the sensor "
                        f"{width}x{height} (need 0 <= {name} < {limit})"
                    )
            t = events["t"]
            if events.size > 1:
                decreasing = np.flatnonzero(t[1:] < t[:-1])
                if decreasing.size:
                    i = int(decreasing[0]) + 1
                    raise ValueError(
                        f"timestamps are not sorted: t[{i}] = {t[i]} < t[{i - 1}] = {t[i - 1]}"
                    )
            if not np.isin(events["p"], [0, 1]).all():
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
      A view of ``events``; O(log n), no mask over the stream.

    Raises:
      TypeError: ``events`` is not an event stream, or a bound is not a number.
    """
    names = getattr(getattr(events, "dtype", None), "names", None)
    if names is None or "t" not in names:
        raise TypeError(
            "events must be an event stream (structured array with a 't' field, see "
            f"flash_jax.make_events), got {type(events).__name__}"
        )
    for name, bound in (("t0", t0), ("t1", t1)):
        if bound is not None and (
            isinstance(bound, bool)
            or not np.isscalar(bound)
            or not np.issubdtype(np.asarray(bound).dtype, np.number)
        ):
            raise TypeError(f"{name} must be a number of microseconds or None, got {bound!r}")
    t = events["t"]
    lo = 0 if t0 is None else int(np.searchsorted(t, t0, side="left"))
    hi = len(t) if t1 is None else int(np.searchsorted(t, t1, side="left"))
    return events[lo : max(lo, hi)]
