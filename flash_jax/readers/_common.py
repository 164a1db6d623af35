"""Helpers shared by the readers: the :class:`EventFile` result and checks."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..events import check_sensor_size, events_between, make_events

__all__ = ["EventFile"]


@dataclass(frozen=True)
class EventFile:
    """What a reader returns.

    Attributes:
      events: the event stream, :data:`flash_jax.EVENT_DTYPE`, shape ``(n,)``,
        ``t`` in microseconds on the file's own clock (absolute Unix µs for
        the Brisbane/QCR parquet releases).
      sensor_size: ``(width, height)`` the coordinates were checked against.
      metadata: facts about the source: ``format``, ``path`` and
        format-specific entries (row groups read, ``t_offset_us``, ...).
    """

    events: np.ndarray
    sensor_size: tuple[int, int]
    metadata: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.events)


def check_path(path) -> Path:
    path = Path(os.fspath(path))
    if not path.exists():
        raise FileNotFoundError(f"event file not found: {path}")
    if path.is_dir():
        raise IsADirectoryError(f"expected an event file, got a directory: {path}")
    return path


def resolve_sensor_size(requested, declared, *, fmt: str, path) -> tuple[int, int]:
    """The sensor size to validate against: the file's, the caller's, or an error."""
    if requested is not None:
        requested = check_sensor_size(requested)
    if declared is not None:
        declared = check_sensor_size(declared)
    if requested is not None and declared is not None and requested != declared:
        raise ValueError(
            f"{path}: the file declares a {declared[0]}x{declared[1]} sensor but "
            f"sensor_size={requested} was passed"
        )
    size = requested if requested is not None else declared
    if size is None:
        raise ValueError(
            f"{path}: {fmt} files do not record the sensor size; pass "
            "sensor_size=(width, height), e.g. (346, 260) for a DAVIS346"
        )
    return size


def check_t_range(t_range_us):
    """Normalise ``t_range_us`` to ``(t0 | None, t1 | None)`` integers."""
    if t_range_us is None:
        return None, None
    try:
        t0, t1 = t_range_us
    except (TypeError, ValueError):
        raise TypeError(f"t_range_us must be a pair (t0, t1), got {t_range_us!r}") from None
    t0 = None if t0 is None else int(t0)
    t1 = None if t1 is None else int(t1)
    if t0 is not None and t1 is not None and t1 < t0:
        raise ValueError(f"t_range_us must have t0 <= t1, got ({t0}, {t1})")
    return t0, t1


def finish(t, x, y, p, *, sensor_size, sort, t_range_us, path) -> np.ndarray:
    """make_events with the file path in error messages, then the time range."""
    try:
        events = make_events(t, x, y, p, sensor_size=sensor_size, sort=sort)
    except (ValueError, TypeError) as err:
        raise type(err)(f"{path}: {err}") from None
    t0, t1 = check_t_range(t_range_us)
    if t0 is not None or t1 is not None:
        events = events_between(events, t0, t1).copy()
    return events


def sorted_or_raise(events: np.ndarray, *, sort: bool, path) -> np.ndarray:
    """Check global order of an already-validated stream (e.g. chunk boundaries)."""
    t = events["t"]
    if t.size > 1:
        bad = np.flatnonzero(t[1:] < t[:-1])
        if bad.size:
            if not sort:
                i = int(bad[0]) + 1
                raise ValueError(
                    f"{path}: timestamps are not sorted: t[{i}] = {t[i]} < "
                    f"t[{i - 1}] = {t[i - 1]} (pass sort=True to sort them)"
                )
            events = events[np.argsort(t, kind="stable")]
    return events
