"""Helpers shared by the readers: the :class:`EventFile` result and checks."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from ..events import (
    EVENT_DTYPE,
    check_sensor_size,
    events_between,
    make_events,
    make_events_from_records,
    time_bound_us,
)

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


def percent_header_lines(head: bytes) -> list[str]:
    """The leading ``%`` lines of a Prophesee header (EVT ``.raw``, DAT), stripped and
    lower-cased; ``head`` is the file's first bytes."""
    lines = []
    for raw in head.split(b"\n"):
        if not raw.startswith(b"%"):
            break
        lines.append(raw.decode("latin-1").strip().lower())
    return lines


def is_rust_panic(err: BaseException) -> bool:
    """Whether ``err`` is a Rust panic inside a decoder extension (faery, aedat):
    pyo3's ``PanicException`` derives from BaseException, so ``except Exception``
    does not catch it; readers turn it into their ValueError."""
    return type(err).__name__ == "PanicException"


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
    """Normalise ``t_range_us`` to ``(t0 | None, t1 | None)`` exact integers.

    The one time-range rule of every reader and :func:`flash_jax.iter_events`:
    keep ``t0 <= t < t1`` on the exact value of each bound, i.e.
    ``t >= ceil(t0)`` and ``t < ceil(t1)`` for integer µs timestamps
    (:func:`flash_jax.events.time_bound_us`: ints, floats, numpy scalars,
    Fraction and Decimal, ceiling computed without a float round trip).

    Raises:
      TypeError: not a pair, or a bound that is a bool, string or non-number.
      ValueError: a NaN or infinite bound, or ``t1 < t0``.
    """
    if t_range_us is None:
        return None, None
    if isinstance(t_range_us, str | bytes) or not hasattr(t_range_us, "__len__"):
        raise TypeError(f"t_range_us must be a pair (t0, t1), got {t_range_us!r}")
    try:
        t0, t1 = t_range_us
    except (TypeError, ValueError):
        raise TypeError(f"t_range_us must be a pair (t0, t1), got {t_range_us!r}") from None
    t0 = time_bound_us("t_range_us[0]", t0)
    t1 = time_bound_us("t_range_us[1]", t1)
    if t0 is not None and t1 is not None and t1 < t0:
        raise ValueError(f"t_range_us must have t0 <= t1, got ({t0}, {t1})")
    return t0, t1


#: Microseconds per unit of the time units readers convert.
US_PER_UNIT = {"s": 10**6, "ms": 10**3, "us": 1}
_INT64_MAX = 2**63 - 1


def time_to_us(t, time_unit: str, *, name: str) -> np.ndarray:
    """Timestamps in ``time_unit`` as int64 µs: integers exactly, floats rounded to
    the nearest microsecond (ties to even) from their exact binary value.

    A float second is rarely a whole number of µs in binary (``1.000001`` is
    ``1.00000099999999991773...``), so truncating ``t * 1e6`` would move events
    one µs early; rounding the exact product to nearest undoes the float
    representation whenever the writer stored the float nearest to a whole µs
    (true up to ``2**52`` µs, 142 years, where a float64 still resolves
    0.5 µs). The product is formed in float64 and only values within one ulp
    of a half-microsecond are recomputed with exact rationals, so the result
    equals ``round(Fraction(t) * US_PER_UNIT[time_unit])`` for every element.
    Rounding is monotone: sorted input stays sorted. Memory: ~4 float64
    temporaries per element.

    Args:
      t: 1-D integer or floating array.
      time_unit: ``"s"``, ``"ms"`` or ``"us"``.
      name: the column's name for error messages (e.g. ``"f.h5: /raw_events/t"``).

    Raises:
      ValueError: NaN/infinite values, or times beyond int64 µs.
      TypeError: not an integer or floating array.
    """
    if time_unit not in US_PER_UNIT:
        raise ValueError(f"time_unit must be one of {tuple(US_PER_UNIT)}, got {time_unit!r}")
    scale = US_PER_UNIT[time_unit]
    t = np.asarray(t)
    if t.dtype.kind in "iu":
        if scale == 1 or t.size == 0:
            return t
        lo, hi = int(t.min()), int(t.max())
        if max(abs(lo), abs(hi)) * scale > _INT64_MAX:
            raise ValueError(f"{name}: times in {time_unit} overflow int64 microseconds")
        return t.astype(np.int64) * np.int64(scale)
    if t.dtype.kind != "f":
        raise TypeError(f"{name} must hold integer or floating times, has dtype {t.dtype}")
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} holds a non-finite time: t[{i}] = {t[i]}")
    if t.dtype.itemsize > 8:  # longdouble: exact per element
        return np.array([round(Fraction(*v.as_integer_ratio()) * scale) for v in t], np.int64)
    prod = t.astype(np.float64) * scale
    if prod.size and float(np.abs(prod).max()) >= 2.0**63:
        raise ValueError(f"{name}: times in {time_unit} overflow int64 microseconds")
    out = np.rint(prod)  # nearest, ties to even, of the rounded product
    # The float product is within half an ulp of the exact one, so only a product
    # within one ulp of a half-integer can round the other way: recompute those exactly.
    near = np.abs(prod - np.floor(prod) - 0.5) <= np.spacing(np.abs(prod))
    result = out.astype(np.int64)
    for i in np.flatnonzero(near):
        result[i] = round(Fraction(float(t[i])) * scale)
    return result


def finish(t, x, y, p, *, sensor_size, sort, t_range_us, path, t_offset=0) -> np.ndarray:
    """make_events with the file path in error messages, then the time range."""
    try:
        events = make_events(t, x, y, p, sensor_size=sensor_size, sort=sort, t_offset=t_offset)
    except (ValueError, TypeError) as err:
        raise type(err)(f"{path}: {err}") from None
    t0, t1 = check_t_range(t_range_us)
    if t0 is not None or t1 is not None:
        events = events_between(events, t0, t1).copy()
    return events


def finish_records(records, *, sensor_size, sort, t_range_us, path, p="p") -> np.ndarray:
    """:func:`finish` for one structured array: zero-copy when its layout is EVENT_DTYPE's."""
    assembler = ChunkAssembler(sensor_size=sensor_size, sort=sort, t_range_us=t_range_us, path=path)
    events = assembler.add_records(records, p=p)
    return events.copy() if t_range_us is not None else events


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


class ChunkAssembler:
    """Validates a stream chunk by chunk: each chunk through :func:`make_events`,
    the order across chunk boundaries, and the time range.

    Used by the streaming readers; :meth:`concatenate` joins the chunks once
    (the only copy of event size beyond the chunks themselves).
    """

    def __init__(self, *, sensor_size, sort, t_range_us, path):
        self.sensor_size = sensor_size
        self.sort = sort
        self.t0, self.t1 = check_t_range(t_range_us)
        self.path = path
        self.seen = 0
        self.last_t = None
        self.past_end = False

    def add(self, t, x, y, p, *, out=None, t_offset=0) -> np.ndarray:
        """One validated chunk from columns (already cut to the time range; written
        into ``out`` when given, ``t_offset`` added, see :func:`flash_jax.make_events`)."""
        try:
            chunk = make_events(
                t, x, y, p, sensor_size=self.sensor_size, sort=self.sort, out=out, t_offset=t_offset
            )
        except (ValueError, TypeError) as err:
            raise type(err)(
                f"{self.path}: in the chunk starting at event {self.seen}: {err}"
            ) from None
        return self._accept(chunk)

    def add_records(self, records, *, p="p", guaranteed=frozenset()) -> np.ndarray:
        """One validated chunk from a structured array; a zero-copy view when its
        layout is :data:`EVENT_DTYPE`'s (see :func:`flash_jax.events.make_events_from_records`,
        also for ``guaranteed``: the invariants the decoder's tested contract ensures)."""
        try:
            chunk = make_events_from_records(
                records, sensor_size=self.sensor_size, sort=self.sort, p=p, guaranteed=guaranteed
            )
        except (ValueError, TypeError) as err:
            raise type(err)(
                f"{self.path}: in the chunk starting at event {self.seen}: {err}"
            ) from None
        return self._accept(chunk)

    def _accept(self, chunk) -> np.ndarray:
        if len(chunk):
            first = int(chunk["t"][0])
            if not self.sort and self.last_t is not None and first < self.last_t:
                raise ValueError(
                    f"{self.path}: timestamps are not sorted: t[{self.seen}] = {first} < "
                    f"t[{self.seen - 1}] = {self.last_t} (pass sort=True to sort them)"
                )
            self.last_t = int(chunk["t"][-1])
        self.seen += len(chunk)
        if self.t0 is not None or self.t1 is not None:
            if not self.sort and self.t1 is not None and self.last_t is not None:
                self.past_end = self.last_t >= self.t1
            chunk = events_between(chunk, self.t0, self.t1)
        return chunk

    @staticmethod
    def concatenate(chunks, *, sort, path) -> np.ndarray:
        """Join validated chunks; with ``sort`` sort the whole stream (stable)."""
        if not chunks:
            return np.empty(0, EVENT_DTYPE)
        if len(chunks) == 1 and chunks[0].base is None:
            events = chunks[0]
        else:
            # Byte copies: np.concatenate of structured arrays copies field by field.
            events = np.empty(sum(len(c) for c in chunks), EVENT_DTYPE)
            np.concatenate(
                [np.ascontiguousarray(c).view(np.uint8) for c in chunks], out=events.view(np.uint8)
            )
        if sort:
            events = sorted_or_raise(events, sort=True, path=path)
        return events
