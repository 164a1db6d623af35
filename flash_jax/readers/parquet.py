"""Parquet event tables (Brisbane-Event-VPR and QCR-Event-VPR later releases).

Columns ``t, x, y, p`` (other columns are ignored); ``t`` is integer
microseconds (absolute Unix µs in those releases) or an Arrow timestamp.
The file is read one row group at a time, each validated straight into the
preallocated result (:func:`read_parquet`) or yielded (:func:`iter_parquet`).
A time range is pushed down: row groups whose ``t`` statistics lie outside
it are never read, the rest are filtered exactly.
"""

from __future__ import annotations

import numpy as np

from ..events import EVENT_DTYPE
from ._common import (
    ChunkAssembler,
    EventFile,
    check_path,
    check_t_range,
    resolve_sensor_size,
    sorted_or_raise,
)

__all__ = ["iter_parquet", "read_parquet"]

_COLUMNS = ("t", "x", "y", "p")


def _import_pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:  # pragma: no cover - pyarrow is in the test extra
        raise ImportError(
            "reading parquet event tables needs pyarrow: pip install flash-jax[parquet]"
        ) from err
    return pa, pq


def _to_numpy(pa, column, name, path):
    if pa.types.is_timestamp(column.type):
        column = column.cast(pa.timestamp("us")).cast(pa.int64())
    if column.null_count:
        raise ValueError(f"{path}: column {name!r} holds {column.null_count} null value(s)")
    return column.to_numpy(zero_copy_only=False)


def _open_parquet(path, sensor_size, t_range_us, columns):
    pa, pq = _import_pyarrow()
    path = check_path(path)
    size = resolve_sensor_size(sensor_size, None, fmt="parquet", path=path)
    names = {c: c for c in _COLUMNS}
    if columns:
        unknown = set(columns) - set(_COLUMNS)
        if unknown:
            raise ValueError(f"columns= maps unknown fields {sorted(unknown)}; use t, x, y, p")
        names.update(columns)
    t0, t1 = check_t_range(t_range_us)
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as err:
        raise ValueError(f"{path}: not a readable parquet file ({err})") from None
    schema_names = pf.schema_arrow.names
    missing = [f"{c}->{names[c]!r}" for c in _COLUMNS if names[c] not in schema_names]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; the table has {schema_names}")
    meta = pf.metadata
    t_index = schema_names.index(names["t"])
    keep = []
    total = 0
    for g in range(meta.num_row_groups):
        rg = meta.row_group(g)
        stats = rg.column(t_index).statistics
        if (t0 is not None or t1 is not None) and stats is not None and stats.has_min_max:
            lo, hi = _as_us(stats.min), _as_us(stats.max)
            if (t0 is not None and hi < t0) or (t1 is not None and lo >= t1):
                continue
        keep.append(g)
        total += rg.num_rows
    return pa, pf, path, size, names, keep, total


def _row_groups(pa, pf, path, names, keep):
    """(row group index, [t, x, y, p] numpy columns) for each kept row group."""
    for g in keep:
        try:
            table = pf.read_row_group(g, columns=[names[c] for c in _COLUMNS])
        except (pa.ArrowException, OSError) as err:
            raise ValueError(f"{path}: row group {g} is truncated or corrupt ({err})") from None
        yield g, [_to_numpy(pa, table.column(names[c]), names[c], path) for c in _COLUMNS]


def _add(assembler, g, arrays, out=None):
    try:
        return assembler.add(*arrays, out=out)
    except (ValueError, TypeError) as err:
        raise type(err)(f"{err} (row group {g})") from None


def iter_parquet(path, *, sensor_size=None, sort=False, t_range_us=None, columns=None):
    """Yield validated chunks, one per row group read (arguments as :func:`read_parquet`).

    Memory: one row group at a time. Order across row groups is checked.
    """
    pa, pf, path, size, names, keep, _ = _open_parquet(path, sensor_size, t_range_us, columns)
    assembler = ChunkAssembler(sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    for g, arrays in _row_groups(pa, pf, path, names, keep):
        chunk = _add(assembler, g, arrays)
        if len(chunk):
            yield chunk


def read_parquet(path, *, sensor_size=None, sort=False, t_range_us=None, columns=None) -> EventFile:
    """Read a parquet event table.

    The row groups are validated one by one straight into one preallocated
    result (the row count is in the footer), so the memory beyond the result
    is one row group of Arrow and numpy columns.

    Args:
      path: the ``.parquet`` file.
      sensor_size: ``(width, height)``, required (parquet records none; the
        Brisbane/QCR DAVIS346 is ``(346, 260)``).
      sort: sort unsorted timestamps (stable) instead of raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1``; row groups
        entirely outside are skipped using their statistics.
      columns: optional mapping from ``t, x, y, p`` to the file's column
        names, e.g. ``{"t": "timestamp", "p": "polarity"}``.

    Returns:
      An :class:`EventFile`; ``metadata`` has ``row_groups`` (in the file) and
      ``row_groups_read``.

    Raises:
      FileNotFoundError, ValueError (not parquet, corrupt, missing column,
      nulls, unsorted, outside the sensor), ImportError (no pyarrow).
    """
    pa, pf, path, size, names, keep, total = _open_parquet(path, sensor_size, t_range_us, columns)
    assembler = ChunkAssembler(sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    result = np.empty(total, EVENT_DTYPE)
    n = 0
    for g, arrays in _row_groups(pa, pf, path, names, keep):
        k = len(arrays[0])
        if n + k > total:
            raise ValueError(f"{path}: row group {g} has more rows than the footer declares")
        chunk = _add(assembler, g, arrays, out=result[n : n + k])
        m = len(chunk)
        if m and chunk.ctypes.data != result[n:].ctypes.data:
            result[n : n + m] = chunk.copy()  # a time range kept a later sub-slice
        n += m
    events = result if n == total else result[:n].copy()
    if sort:
        events = sorted_or_raise(events, sort=True, path=path)
    meta = pf.metadata
    info = {
        "format": "parquet",
        "path": str(path),
        "row_groups": meta.num_row_groups,
        "row_groups_read": len(keep),
        "rows_in_file": meta.num_rows,
    }
    return EventFile(events, size, info)


def _as_us(value) -> int:
    """Row-group statistic -> int µs (ints pass; datetimes are converted)."""
    if hasattr(value, "timestamp"):
        import datetime as _dt

        if value.tzinfo is None:
            value = value.replace(tzinfo=_dt.UTC)
        delta = value - _dt.datetime(1970, 1, 1, tzinfo=_dt.UTC)
        return (delta.days * 86_400 + delta.seconds) * 1_000_000 + delta.microseconds
    return int(value)
