"""Plain-text events, one ``t x y p`` per line (UZH, rpg_e2vid, integer-µs CSV).

``t`` is a decimal number of seconds (``time_unit="s"``, the UZH and
rpg_e2vid layout) or of microseconds (``time_unit="us"``). It is converted
to integer microseconds **from the decimal digits**, never through a float,
so ``1587452593.000001`` stays exact: digits below 1 µs are rounded half up
(for half-up rounding only the first digit below the microsecond matters,
so rpg_e2vid's 12-decimal ``1589163147.368868112564`` gives
``1589163147368868`` exactly). Scientific notation and negative times are
rejected.

``time_unit=None`` (the default) tells the unit from the values where that
is unambiguous: a ``t`` column with a decimal point is seconds; an
all-integer ``t`` column whose values span more than 100 000 (27 hours if
they were seconds) is microseconds (``913716224,35,443,1``); any other
all-integer column raises and asks for ``time_unit=``. The unit is decided
on the first chunk of lines and kept for the file.

Layout: blank lines and lines starting with ``#`` are skipped. A first data
line of exactly two integers is a ``width height`` header (rpg_e2vid's
``extract_events_from_rosbag.py`` writes one), which then declares the
sensor size; otherwise the file records none and ``sensor_size=`` is
required. Columns are separated by whitespace or commas. Polarity may be
0/1 or -1/+1. A ``.zip`` holding exactly one text file (rpg_e2vid's default
output) is read as that file.

Speed: with ``pyarrow`` installed, lines are split by ``pyarrow.csv`` in
blocks and ``t`` is parsed by numpy from the digits (one vector operation
per character column), falling back to the line-by-line reader (same
results, exact error messages with line numbers) when a block does not fit
the single-delimiter layout (repeated spaces, ``#`` lines after the start,
bad values). ``experiments/reader_speed.py`` measures both.
"""

from __future__ import annotations

import io
import zipfile

import numpy as np

from ..events import check_int
from ._common import ChunkAssembler, EventFile, check_path, resolve_sensor_size

__all__ = ["iter_text", "parse_decimal_us", "read_text"]

_SCALE = {"s": 6, "us": 0}
_INT64_MAX = np.iinfo(np.int64).max
#: An all-integer t column spanning more than this is microseconds (27.8 h if seconds).
US_SPAN_THRESHOLD = 100_000
_DOT, _ZERO = 46, 48


def _check_unit(time_unit):
    if time_unit is not None and time_unit not in _SCALE:
        raise ValueError(f"time_unit must be one of {tuple(_SCALE)} or None, got {time_unit!r}")


def _combine(whole, first7, shift):
    """µs from the integer part and the first 7 fraction digits (as an int 0..9999999)."""
    if shift:
        if whole.size and whole.max() > (_INT64_MAX // 10**shift) - 1:
            raise ValueError("timestamps overflow int64 microseconds")
        return whole * 10**shift + first7 // 10 + (first7 % 10 >= 5)
    return whole + (first7 // 10**6 >= 5)


def parse_decimal_us(values, *, time_unit: str = "s") -> np.ndarray:
    """Exact decimal strings -> int64 microseconds.

    Args:
      values: 1-D array-like of strings such as ``"12.000025"``; any number
        of decimals.
      time_unit: ``"s"`` (seconds) or ``"us"`` (microseconds).

    Returns:
      int64 array, shape ``(n,)``, rounded half up below 1 µs (exact: the
      digits are read as integers).

    Raises:
      ValueError: a value that is not a plain non-negative decimal, or one
        that overflows int64 microseconds.
    """
    if time_unit not in _SCALE:
        raise ValueError(f"time_unit must be one of {tuple(_SCALE)}, got {time_unit!r}")
    s = np.asarray(values, dtype=str)
    if s.size == 0:
        return np.empty(0, np.int64)
    whole, first7, _ = _parse_decimal_parts(s)
    return _combine(whole, first7, _SCALE[time_unit])


def _parse_t_arrow(column):
    """pyarrow string/binary column -> (whole, first 7 fraction digits, has_dot) or None.

    None when a value is not a plain non-negative decimal with at most 18
    integer digits (the caller then reruns the exact line reader for its
    error message).
    """
    arr = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    n = len(arr)
    if arr.null_count:
        return None
    offs_dtype = np.int64 if str(arr.type) in ("large_string", "large_binary") else np.int32
    offsets = np.frombuffer(arr.buffers()[1], offs_dtype)[arr.offset : arr.offset + n + 1]
    data = np.frombuffer(arr.buffers()[2], np.uint8)
    lengths = np.diff(offsets)
    whole = np.zeros(n, np.int64)
    first7 = np.zeros(n, np.int64)
    has_dot = False
    if n == 0:
        return whole, first7, has_dot
    if lengths.min() < 1 or lengths.max() > 64:
        return None
    present = np.flatnonzero(np.bincount(lengths))
    for length in present.tolist():
        if len(present) == 1:
            rows = None
            start = int(offsets[0])
            mat = data[start : start + n * length].reshape(n, length)
        else:
            rows = np.flatnonzero(lengths == length)
            mat = data[offsets[rows][:, None] + np.arange(length)]
        parsed = _parse_fixed_width(mat)
        if parsed is None:
            return None
        w, f, dot = parsed
        has_dot |= dot
        if rows is None:
            whole, first7 = w, f
        else:
            whole[rows] = w
            first7[rows] = f
    return whole, first7, has_dot


def _parse_fixed_width(mat):
    """Rows of equal length -> (integer part, first 7 fraction digits, has a dot) or None.

    All rows must have their decimal point in the same column (or none) and
    digits everywhere else; then each column is one vector operation.
    """
    m, length = mat.shape
    first = mat[0].tobytes()
    k = first.find(b".")
    digits = mat - np.uint8(_ZERO)  # one pass; '.' becomes 254
    bad = digits > 9
    if k >= 0:
        if not (mat[:, k] == _DOT).all():
            return None
        bad[:, k] = False
    if bad.any():
        return None
    dp = length if k < 0 else k
    if dp > 18 or (k == 0 and length == 1):
        return None
    w = np.zeros(m, np.int64)
    for j in range(dp):
        w *= 10
        w += digits[:, j]
    f = np.zeros(m, np.int64)
    for j in range(7):
        f *= 10
        if dp + 1 + j < length:
            f += digits[:, dp + 1 + j]
    return w, f, k >= 0


def _sniff_unit(has_dot, whole, path, time_unit):
    if time_unit is not None:
        return time_unit
    if has_dot:
        return "s"
    span = int(whole.max() - whole.min()) if whole.size else 0
    if span > US_SPAN_THRESHOLD:
        return "us"
    raise ValueError(
        f"{path}: the t column holds only integers spanning {span}, which could be seconds "
        "or microseconds; pass time_unit='s' or time_unit='us'"
    )


def _open_binary(path):
    """(binary stream, member name or None): a zip with one text file is opened inside."""
    with open(path, "rb") as fh:
        head = fh.read(4)
    if head not in (b"PK\x03\x04", b"PK\x05\x06"):
        return open(path, "rb"), None
    try:
        zf = zipfile.ZipFile(path)
        members = [m for m in zf.namelist() if not m.endswith("/")]
    except zipfile.BadZipFile as err:
        raise ValueError(f"{path}: zip archive is truncated or corrupt ({err})") from None
    if len(members) != 1:
        zf.close()
        raise ValueError(
            f"{path}: a zipped text event file must hold exactly one file, it holds {members}"
        )
    return zf.open(members[0]), members[0]


def _preamble(stream, path):
    """(bytes of leading blank/# lines and the header line, declared size, first data line)."""
    consumed = 0
    declared = None
    while True:
        line = stream.readline()
        if not line:
            return consumed, declared, None
        stripped = line.strip()
        if not stripped or stripped.startswith(b"#"):
            consumed += len(line)
            continue
        fields = stripped.replace(b",", b" ").split()
        if declared is None and len(fields) == 2 and all(f.isdigit() for f in fields):
            declared = (int(fields[0]), int(fields[1]))
            consumed += len(line)
            continue
        return consumed, declared, stripped


def iter_text(
    path,
    *,
    sensor_size=None,
    sort=False,
    t_range_us=None,
    time_unit=None,
    chunk_lines: int = 1_000_000,
    info=None,
):
    """Yield validated event chunks of a text file (arguments as :func:`read_text`).

    Memory: one block of lines (fast path, ~``chunk_lines`` lines) at a time.
    ``info`` (a dict) receives ``sensor_size``, ``header`` and ``time_unit``.
    """
    path = check_path(path)
    _check_unit(time_unit)
    chunk_lines = check_int("chunk_lines", chunk_lines, minimum=1)
    stream, member = _open_binary(path)
    with stream:
        try:
            skip, declared, first = _preamble(stream, path)
        except UnicodeDecodeError:  # pragma: no cover - bytes are not decoded here
            raise
    size = resolve_sensor_size(sensor_size, declared, fmt="text", path=path)
    state = {"unit": time_unit, "yielded": 0}
    if info is not None:
        info.update(sensor_size=size, header=declared, member=member)
    assembler = ChunkAssembler(sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    fast = _fast_blocks(path, skip, first, chunk_lines, state) if first is not None else iter(())
    try:
        for t_parts, x, y, p in fast:
            chunk = assembler.add(_to_us(t_parts, state, path), x, y, p)
            state["yielded"] += len(x)
            if info is not None:
                info["time_unit"] = state["unit"]
            if len(chunk):
                yield chunk
            if assembler.past_end:
                return
        return
    except _SlowPath:
        pass
    # The exact line reader, from where the fast path stopped.
    done = state["yielded"]
    for t_parts, x, y, p in _slow_blocks(path, chunk_lines, state):
        if done >= len(x):
            done -= len(x)
            continue
        if done:
            t_parts = tuple(a[done:] for a in t_parts[:2]) + (t_parts[2],)
            x, y, p = x[done:], y[done:], p[done:]
            done = 0
        chunk = assembler.add(_to_us(t_parts, state, path), x, y, p)
        if info is not None:
            info["time_unit"] = state["unit"]
        if len(chunk):
            yield chunk
        if assembler.past_end:
            return


class _SlowPath(Exception):
    """The fast path cannot parse a block: rerun with the line reader."""


def _to_us(t_parts, state, path):
    whole, first7, has_dot = t_parts
    if state["unit"] is None:
        state["unit"] = _sniff_unit(has_dot, whole, path, None)
    try:
        return _combine(whole, first7, _SCALE[state["unit"]])
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def _fast_blocks(path, skip, first, chunk_lines, state):
    try:
        import pyarrow as pa
        import pyarrow.csv as pcsv
    except ImportError:
        raise _SlowPath from None
    delimiter = b"," if b"," in first else b"\t" if b"\t" in first else b" "
    fields = first.split(delimiter)
    if len(fields) != 4 or any(not f.strip() or f != f.strip() for f in fields):
        raise _SlowPath
    stream, _ = _open_binary(path)
    with stream:
        stream.read(skip)
        block = max(1 << 16, min(1 << 24, 32 * chunk_lines))
        try:
            reader = pcsv.open_csv(
                stream,
                read_options=pcsv.ReadOptions(column_names=list("txyp"), block_size=block),
                parse_options=pcsv.ParseOptions(delimiter=delimiter.decode(), quote_char=False),
                convert_options=pcsv.ConvertOptions(
                    column_types={
                        "t": pa.binary(),  # digits are checked here; no UTF-8 pass
                        # Narrow types: out-of-range values fail here and the line
                        # reader then reports them exactly.
                        "x": pa.uint16(),
                        "y": pa.uint16(),
                        "p": pa.int8(),
                    }
                ),
            )
            for batch in reader:
                parsed = _parse_t_arrow(batch.column(0))
                if parsed is None or any(batch.column(k).null_count for k in (1, 2, 3)):
                    raise _SlowPath
                x, y, p = (batch.column(k).to_numpy() for k in (1, 2, 3))
                yield parsed, x, y, p
        except (pa.ArrowInvalid, UnicodeDecodeError):
            raise _SlowPath from None


def _slow_blocks(path, chunk_lines, state):
    """The line-by-line reader: exact errors with line numbers."""
    stream, _ = _open_binary(path)
    header_checked = False
    buffer: list[str] = []
    line_nos: list[int] = []
    text = io.TextIOWrapper(stream, encoding="ascii")
    try:
        with text:
            for line_no, line in enumerate(text, start=1):
                stripped = line.strip()
                if not stripped or stripped.startswith("#"):
                    continue
                if not header_checked:
                    header_checked = True
                    fields = stripped.replace(",", " ").split()
                    if len(fields) == 2 and all(f.isdigit() for f in fields):
                        continue
                buffer.append(stripped)
                line_nos.append(line_no)
                if len(buffer) >= chunk_lines:
                    yield _parse_lines(buffer, line_nos, path)
                    buffer, line_nos = [], []
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a text event file (byte {err.start} is not ASCII)") from None
    if buffer:
        yield _parse_lines(buffer, line_nos, path)


def _parse_lines(lines, line_nos, path):
    tokens = " ".join(lines).replace(",", " ").split()
    if len(tokens) != 4 * len(lines):
        for line, no in zip(lines, line_nos, strict=True):
            n = len(line.replace(",", " ").split())
            if n != 4:
                raise ValueError(
                    f"{path}, line {no}: expected 4 columns 't x y p', got {n}: {line!r}"
                )
    t_strings = np.asarray(tokens[0::4])
    try:
        # Parsed as microseconds with one sub-µs digit kept, to stay unit-independent.
        whole, first7, has_dot = _parse_decimal_parts(t_strings)
    except ValueError as err:
        raise ValueError(
            f"{path}: {err} (rows counted from the chunk starting at line {line_nos[0]})"
        ) from None
    out = []
    for k, name in ((1, "x"), (2, "y"), (3, "p")):
        column = np.asarray(tokens[k::4])
        try:
            out.append(column.astype(np.int64))
        except ValueError:
            raise ValueError(
                f"{path}: column {name} holds a value that is not an integer"
            ) from None
        except OverflowError:
            i = int(np.argmax(np.char.str_len(column)))
            raise ValueError(
                f"{path}: column {name} holds {str(column[i])!r} (line {line_nos[i]}), which "
                "overflows int64"
            ) from None
    return (whole, first7, has_dot), *out


def _parse_decimal_parts(s):
    """Strings -> (integer part, first 7 fraction digits, any dot) with parse_decimal_us' checks."""
    parts = np.char.partition(s, ".")
    int_part, dot, frac = parts[..., 0], parts[..., 1], parts[..., 2]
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
    lengths = np.char.str_len(int_part)
    if lengths.max() > 18:
        i = int(np.argmax(lengths))
        raise ValueError(f"timestamp {str(s[i])!r} (row {i}) overflows int64 microseconds")
    whole = np.where(lengths == 0, "0", int_part).astype(np.int64)
    first7 = np.char.ljust(frac.astype("U7"), 7, "0").astype(np.int64)
    return whole, first7, bool((np.char.str_len(dot) > 0).any())


def read_text(
    path,
    *,
    sensor_size=None,
    sort=False,
    t_range_us=None,
    time_unit=None,
    chunk_lines: int = 1_000_000,
) -> EventFile:
    """Read a ``t x y p`` text file (or a ``.zip`` holding one).

    Args:
      path: the text file.
      sensor_size: ``(width, height)``; required unless the file starts with
        a ``width height`` header (then they must agree).
      sort: sort unsorted timestamps instead of raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1``.
      time_unit: unit of the ``t`` column, ``"s"``, ``"us"``, or None to tell
        it from the values (module docstring).
      chunk_lines: lines parsed per block (bounds the temporary memory).

    Returns:
      An :class:`EventFile`; ``metadata`` has ``time_unit`` (the one used),
      ``header`` (the declared size or None) and ``member`` (inside a zip).

    Raises:
      FileNotFoundError, ValueError (binary/undecodable file, a line without
      4 columns, bad or overflowing numbers, ambiguous unit, unsorted,
      outside the sensor).
    """
    info: dict = {}
    chunks = list(
        iter_text(
            path,
            sensor_size=sensor_size,
            sort=sort,
            t_range_us=t_range_us,
            time_unit=time_unit,
            chunk_lines=chunk_lines,
            info=info,
        )
    )
    path = check_path(path)
    events = ChunkAssembler.concatenate(chunks, sort=sort, path=path)
    meta = {
        "format": "text",
        "path": str(path),
        "time_unit": info.get("time_unit", time_unit),
        "header": info.get("header"),
        "member": info.get("member"),
    }
    return EventFile(events, info["sensor_size"], meta)
