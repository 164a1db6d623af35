"""numpy event files: ``.npy`` structured arrays and ``.npz`` archives.

* ``.npy``: a 1-D structured array with fields ``t, x, y, p`` (any numeric
  dtypes; ``t`` in microseconds; extra fields are ignored).
* ``.npz``: either one structured array under the key ``events``, or four
  1-D arrays ``t, x, y, p``; an optional ``sensor_size`` array
  ``[width, height]`` (integer dtype) declares the sensor.

Files are loaded with ``allow_pickle=False``: object arrays are rejected.
"""

from __future__ import annotations

import tokenize
import zipfile

import numpy as np

from ._common import (
    ChunkAssembler,
    EventFile,
    check_path,
    finish,
    finish_records,
    resolve_sensor_size,
)

__all__ = ["iter_npy", "read_numpy"]

_FIELDS = ("t", "x", "y", "p")
#: What numpy raises on a corrupt ``.npy``/``.npz``: besides the usual, a damaged
#: header dict fails in numpy's tokenizer or literal parser.
_CORRUPT = (ValueError, OSError, EOFError, zipfile.BadZipFile, SyntaxError, tokenize.TokenError)


def _fields_of(arr, path, what):
    names = getattr(arr.dtype, "names", None)
    if names is None:
        raise TypeError(
            f"{path}: {what} must be a structured array with fields {_FIELDS}, "
            f"got dtype {arr.dtype}"
        )
    missing = [f for f in _FIELDS if f not in names]
    if missing:
        raise ValueError(f"{path}: {what} lacks field(s) {missing}; it has {list(names)}")
    if arr.ndim != 1:
        raise ValueError(f"{path}: {what} must be 1-D, has shape {arr.shape}")
    return [arr[f] for f in _FIELDS]


def _declared_size(value, path):
    if value.shape != (2,) or value.dtype.kind not in "iu":
        raise ValueError(
            f"{path}: the 'sensor_size' array must hold two integers [width, height], "
            f"got {value.tolist()!r} (dtype {value.dtype}, shape {value.shape})"
        )
    return tuple(int(v) for v in value)


def _npz_arrays(loaded, path):
    """(declared sensor size or None, [t, x, y, p]) of an open ``.npz``."""
    declared = None
    keys = list(loaded.files)
    try:
        if "sensor_size" in keys:
            declared = _declared_size(loaded["sensor_size"], path)
        if "events" in keys:
            return declared, _fields_of(loaded["events"], path, "'events'")
        missing = [f for f in _FIELDS if f not in keys]
        if missing:
            raise ValueError(
                f"{path}: .npz needs 'events' or arrays {_FIELDS}; missing {missing}, has {keys}"
            )
        return declared, [loaded[f] for f in _FIELDS]
    except ValueError as err:
        if str(err).startswith(str(path)):  # our own check, already naming the file
            raise
        raise ValueError(f"{path}: .npz is truncated or corrupt ({err})") from None
    except _CORRUPT as err:
        raise ValueError(f"{path}: .npz is truncated or corrupt ({err})") from None


def read_numpy(path, *, sensor_size=None, sort=False, t_range_us=None) -> EventFile:
    """Read a ``.npy`` or ``.npz`` event file (layouts in the module docstring).

    Args:
      path: the file.
      sensor_size: ``(width, height)``; required unless an ``.npz`` stores one.
      sort: sort unsorted timestamps instead of raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1``.

    Returns:
      An :class:`EventFile`.

    Raises:
      FileNotFoundError, ValueError (truncated/corrupt, missing fields,
      unsorted, outside the sensor), TypeError (not a structured array).
    """
    path = check_path(path)
    declared = None
    # numpy's np.load(path) leaks its file handle when a damaged zip fails in
    # NpzFile: the file is opened (and closed) here instead.
    with open(path, "rb") as fh:
        try:
            loaded = np.load(fh, allow_pickle=False)
        except _CORRUPT as err:
            raise ValueError(
                f"{path}: not a readable .npy/.npz file, truncated or corrupt ({err})"
            ) from None
        if isinstance(loaded, np.lib.npyio.NpzFile):
            with loaded:
                declared, arrays = _npz_arrays(loaded, path)
    if isinstance(loaded, np.lib.npyio.NpzFile):
        fmt = "npz"
    else:
        _fields_of(loaded, path, "the array")
        size = resolve_sensor_size(sensor_size, None, fmt="npy", path=path)
        events = finish_records(
            loaded, sensor_size=size, sort=sort, t_range_us=t_range_us, path=path
        )
        return EventFile(events, size, {"format": "npy", "path": str(path)})
    size = resolve_sensor_size(sensor_size, declared, fmt=fmt, path=path)
    events = finish(*arrays, sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    return EventFile(events, size, {"format": fmt, "path": str(path)})


def iter_npy(path, *, sensor_size=None, sort=False, t_range_us=None, chunk_events=1 << 20):
    """Yield validated chunks of a ``.npy`` structured array through a memory map.

    Memory: one slice of ``chunk_events`` rows at a time (the file is mapped,
    not read). ``.npz`` archives are compressed/zipped and cannot be mapped:
    :func:`flash_jax.readers.iter_events` loads those whole.
    """
    path = check_path(path)
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except _CORRUPT as err:
        raise ValueError(
            f"{path}: not a readable .npy file, truncated or corrupt ({err})"
        ) from None
    if isinstance(arr, np.lib.npyio.NpzFile):  # pragma: no cover - sniffed as npz
        arr.close()
        raise ValueError(f"{path} is an .npz archive; it cannot be memory-mapped")
    _fields_of(arr, path, "the array")
    size = resolve_sensor_size(sensor_size, None, fmt="npy", path=path)
    assembler = ChunkAssembler(sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    for start in range(0, len(arr), chunk_events):
        part = np.asarray(arr[start : start + chunk_events])
        chunk = assembler.add_records(part)
        if len(chunk):
            yield chunk
        if assembler.past_end:
            return
