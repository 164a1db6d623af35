"""Plain-text events, one ``t x y p`` per line (UZH Event Camera Dataset).

``t`` is a decimal number of seconds (``time_unit="s"``, the UZH layout) or
of microseconds (``time_unit="us"``). It is converted to integer microseconds
**from the decimal string**, never through a float, so ``1587452593.000001``
stays exact: the integer part and up to 9 fractional digits are parsed as
integers, and digits below 1 µs are rounded half up. Scientific notation and
negative times are rejected.

Blank lines and lines starting with ``#`` are skipped. A first data line of
exactly two integers is read as a ``width height`` header (the layout several
event tools write), which then declares the sensor size. Columns may be
separated by whitespace or commas. Polarity may be 0/1 or -1/+1.
"""

from __future__ import annotations

import re

import numpy as np

from ._common import EventFile, check_path, finish, resolve_sensor_size

__all__ = ["parse_decimal_us", "read_text"]

_SCALE = {"s": 6, "us": 0}
_MAX_FRACTION_DIGITS = 9
_NUMBER = re.compile(r"^\d*(\.\d*)?$")


def parse_decimal_us(values, *, time_unit: str = "s") -> np.ndarray:
    """Exact decimal strings -> int64 microseconds.

    Args:
      values: 1-D array-like of strings such as ``"12.000025"``.
      time_unit: ``"s"`` (seconds) or ``"us"`` (microseconds).

    Returns:
      int64 array, shape ``(n,)``, rounded half up below 1 µs.

    Raises:
      ValueError: a value that is not a plain non-negative decimal, or has
        more than 9 fractional digits.
    """
    if time_unit not in _SCALE:
        raise ValueError(f"time_unit must be one of {tuple(_SCALE)}, got {time_unit!r}")
    shift = _SCALE[time_unit]
    s = np.asarray(values, dtype=str)
    if s.size == 0:
        return np.empty(0, np.int64)
    parts = np.char.partition(s, ".")
    int_part, frac = parts[..., 0], parts[..., 2]
    int_ok = np.char.isdigit(int_part) | (np.char.str_len(int_part) == 0)
    frac_ok = np.char.isdigit(frac) | (np.char.str_len(frac) == 0)
    nonempty = (np.char.str_len(int_part) + np.char.str_len(frac)) > 0
    bad = ~(int_ok & frac_ok & nonempty)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"timestamp {str(s[i])!r} (row {i}) is not a plain non-negative decimal "
            "(scientific notation and signs are not accepted)"
        )
    lengths = np.char.str_len(frac)
    if lengths.max() > _MAX_FRACTION_DIGITS:
        i = int(np.argmax(lengths))
        raise ValueError(f"timestamp {str(s[i])!r} has more than {_MAX_FRACTION_DIGITS} decimals")
    digits = int(lengths.max())
    whole = np.where(np.char.str_len(int_part) == 0, "0", int_part).astype(np.int64)
    if digits:
        frac_int = np.char.ljust(frac, digits, "0").astype(np.int64)
    else:
        frac_int = np.zeros(s.shape, np.int64)
    # t_us = whole * 10**shift + round(frac_int * 10**shift / 10**digits)
    if np.any(whole > (np.iinfo(np.int64).max // 10**shift) - 1):
        raise ValueError("timestamps overflow int64 microseconds")
    num = frac_int * 10**shift
    den = 10**digits
    return whole * 10**shift + (2 * num + den) // (2 * den)


def read_text(
    path,
    *,
    sensor_size=None,
    sort=False,
    t_range_us=None,
    time_unit: str = "s",
    chunk_lines: int = 1_000_000,
) -> EventFile:
    """Read a ``t x y p`` text file.

    Args:
      path: the text file.
      sensor_size: ``(width, height)``; required unless the file starts with
        a ``width height`` header (then they must agree).
      sort: sort unsorted timestamps instead of raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1``.
      time_unit: unit of the ``t`` column, ``"s"`` or ``"us"``.
      chunk_lines: lines parsed per chunk (bounds the temporary strings).

    Returns:
      An :class:`EventFile`.

    Raises:
      FileNotFoundError, ValueError (binary/undecodable file, a line without
      4 columns, bad numbers, unsorted, outside the sensor).
    """
    path = check_path(path)
    if time_unit not in _SCALE:
        raise ValueError(f"time_unit must be one of {tuple(_SCALE)}, got {time_unit!r}")
    declared = None
    cols: list[list[np.ndarray]] = [[], [], [], []]
    buffer: list[str] = []
    first_line_no: list[int] = []
    header_checked = False
    try:
        with open(path, encoding="ascii") as fh:
            for line_no, line in enumerate(fh, start=1):
                stripped = line.strip()
                if not stripped or stripped.startswith("#"):
                    continue
                if not header_checked:
                    header_checked = True
                    fields = stripped.replace(",", " ").split()
                    if len(fields) == 2 and all(f.isdigit() for f in fields):
                        declared = (int(fields[0]), int(fields[1]))
                        continue
                buffer.append(stripped)
                first_line_no.append(line_no)
                if len(buffer) >= chunk_lines:
                    _parse_chunk(buffer, first_line_no, cols, time_unit, path)
                    buffer, first_line_no = [], []
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a text event file (byte {err.start} is not ASCII)") from None
    if buffer:
        _parse_chunk(buffer, first_line_no, cols, time_unit, path)
    size = resolve_sensor_size(sensor_size, declared, fmt="text", path=path)
    if cols[0]:
        t, x, y, p = (np.concatenate(c) for c in cols)
    else:
        t = x = y = p = np.empty(0, np.int64)
    events = finish(t, x, y, p, sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    meta = {"format": "text", "path": str(path), "time_unit": time_unit, "header": declared}
    return EventFile(events, size, meta)


def _parse_chunk(lines, line_nos, cols, time_unit, path):
    tokens = " ".join(lines).replace(",", " ").split()
    if len(tokens) != 4 * len(lines):
        for line, no in zip(lines, line_nos, strict=True):
            n = len(line.replace(",", " ").split())
            if n != 4:
                raise ValueError(
                    f"{path}, line {no}: expected 4 columns 't x y p', got {n}: {line!r}"
                )
    try:
        t = parse_decimal_us(tokens[0::4], time_unit=time_unit)
    except ValueError as err:
        raise ValueError(
            f"{path}: {err} (rows counted from the chunk starting at line {line_nos[0]})"
        ) from None
    out = [t]
    for k, name in ((1, "x"), (2, "y"), (3, "p")):
        try:
            out.append(np.asarray(tokens[k::4]).astype(np.int64))
        except ValueError:
            raise ValueError(
                f"{path}: column {name} holds a value that is not an integer"
            ) from None
    for c, arr in zip(cols, out, strict=True):
        c.append(arr)
