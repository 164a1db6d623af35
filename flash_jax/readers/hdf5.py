"""HDF5 event files: the project's own format (read + write), DSEC, raw_events and Metavision.

**flash_jax HDF5 event file** (written by :func:`save_events`)::

    /events/t   int64   (n,)  timestamps, microseconds, sorted non-decreasing
    /events/x   uint16  (n,)  pixel column, 0 <= x < width
    /events/y   uint16  (n,)  pixel row,    0 <= y < height
    /events/p   int8    (n,)  polarity, 1 = ON, 0 = OFF
    attrs (root): format = "flash_jax.events", format_version = 1,
                  sensor_width, sensor_height, plus any user attrs.

**DSEC-style**::

    /events/{x, y, t, p}   t in µs relative to t_offset
    /t_offset              scalar int64 µs (optional, default 0)
    /ms_to_idx             (k,) index of the first event with t >= i * 1000 µs

DSEC files do not store the sensor size (DSEC's cameras are 640x480), so
``sensor_size`` must be passed. The DSEC release compresses the event
datasets with the Blosc filter (HDF5 filter 32001): reading them needs the
``hdf5plugin`` package (in ``flash-jax[readers]``), which is imported when
installed; without it the error names the filter and the package.
Returned timestamps are ``t + t_offset`` (absolute µs) unless ``apply_t_offset=False``.

**raw_events** (e.g. written by ``evlib``'s ``convert_iterator_access_to_hdf5``)::

    /raw_events/t   float   (n,)  seconds (float64); integer t needs time_unit=
    /raw_events/x   int     (n,)  pixel column
    /raw_events/y   int     (n,)  pixel row
    /raw_events/p   bool/int (n,) polarity (True/1 = ON; -1/+1 also read)

Float seconds become integer µs by rounding each exact float value to the
nearest microsecond, ties to even (never truncated: ``1.000001`` s is
stored as ``1.00000099999999991773`` and is 1000001 µs). The layout does not
record the sensor size: ``sensor_size`` is required.

**Prophesee Metavision HDF5** (the Metavision SDK's ``.hdf5`` event files)::

    /CD/events      compound (n,)  x uint16, y uint16, p int16, t int64 (µs)
    /CD/indexes     (k,) (id, ts) seek table (not needed to read)
    /EXT_TRIGGER/   trigger events (ignored)
    attrs (root):   geometry = "WIDTHxHEIGHT", format (the codec, "ECF"), ...

The SDK compresses ``/CD/events`` with Prophesee's ECF codec, HDF5 filter
36559 (0x8ECF): HDF5 decodes it only with Prophesee's ``hdf5_ecf`` plugin
on ``HDF5_PLUGIN_PATH`` (not a Python package); without it reading raises a
ValueError that names the plugin. Files with no filter or a filter this
HDF5 has are read directly.

Any other HDF5 file is refused with the groups and datasets it holds and
the layouts supported (:data:`LAYOUTS`); the layout is told from the
structure by :func:`hdf5_layout`.
"""

from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path

import numpy as np

from ..atomic import atomic_hdf5
from ..events import check_bool, check_sensor_size, events_between, validate_events
from ._common import (
    US_PER_UNIT,
    ChunkAssembler,
    EventFile,
    check_path,
    check_t_range,
    finish,
    resolve_sensor_size,
    time_to_us,
)

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "LAYOUTS",
    "hdf5_layout",
    "iter_hdf5",
    "read_dsec_hdf5",
    "read_hdf5",
    "read_metavision_hdf5",
    "read_raw_events_hdf5",
    "save_events",
]

#: Value of the ``format`` attribute of a flash_jax HDF5 event file.
FORMAT_NAME = "flash_jax.events"
#: Newest ``format_version`` this code writes and reads.
FORMAT_VERSION = 1

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
#: HDF5 filter code of Prophesee's ECF codec (0x8ECF), which Metavision HDF5 files use.
ECF_FILTER = 36559
_RESERVED_ATTRS = ("format", "format_version", "sensor_width", "sensor_height")


def save_events(path, events, *, sensor_size, attrs=None, compression=None) -> Path:
    """Write ``events`` as a flash_jax HDF5 event file, atomically.

    The file is written to a temporary file in the destination folder and
    moved into place with :func:`os.replace`, so a reader never sees a
    half-written file and an interrupted or failed write (a full disk)
    leaves the old file intact and no HDF5 object behind
    (:func:`flash_jax.atomic.atomic_hdf5`).

    Args:
      path: destination file (conventionally ``*.h5``).
      events: event stream, shape ``(n,)`` (validated against ``sensor_size``).
      sensor_size: ``(width, height)`` of the sensor.
      attrs: extra scalar/str attributes stored on the root group (e.g. the
        simulator seed). The names ``format``, ``format_version``,
        ``sensor_width`` and ``sensor_height`` are reserved.
      compression: h5py compression filter for the datasets (``None``,
        ``"lzf"`` or ``"gzip"``).

    Returns:
      The destination path.

    Raises:
      ValueError / TypeError: invalid events, sensor size or attrs.
      OSError: the file could not be written (a full disk: ENOSPC).
    """
    _import_h5py()  # the compression filters

    width, height = check_sensor_size(sensor_size)
    events = validate_events(events, sensor_size=(width, height))
    attrs = dict(attrs or {})
    clash = [k for k in attrs if k in _RESERVED_ATTRS]
    if clash:
        raise ValueError(f"attrs may not use the reserved names {clash}")
    path = Path(os.fspath(path))
    with atomic_hdf5(path) as f:
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["sensor_width"] = width
        f.attrs["sensor_height"] = height
        for key, value in attrs.items():
            f.attrs[key] = value
        group = f.create_group("events")
        chunks = (min(max(len(events), 1), 1 << 20),)
        for name in ("t", "x", "y", "p"):
            group.create_dataset(
                name,
                data=np.ascontiguousarray(events[name]),
                chunks=chunks if len(events) else None,
                compression=compression if len(events) else None,
            )
    return path


#: HDF5 filters that released event files use: code -> (name, how to get a decoder for it).
HDF5_FILTERS = {
    32001: ("Blosc", "pip install hdf5plugin (in flash-jax[readers]; DSEC releases use Blosc)"),
    32004: ("LZ4", "pip install hdf5plugin (in flash-jax[readers])"),
    32008: ("Bitshuffle", "pip install hdf5plugin (in flash-jax[readers])"),
    32015: ("Zstandard", "pip install hdf5plugin (in flash-jax[readers])"),
    307: ("bzip2", "pip install hdf5plugin (in flash-jax[readers])"),
    ECF_FILTER: (
        "ECF, Prophesee's event codec",
        "Prophesee's ECF HDF5 plugin could not be loaded: install hdf5_ecf "
        "(github.com/prophesee-ai/hdf5_ecf; also shipped with OpenEB and the Metavision SDK) "
        "and set HDF5_PLUGIN_PATH to the folder holding its library",
    ),
}


def _import_h5py():
    """h5py, with the hdf5plugin filters (Blosc for DSEC, ...) registered when installed."""
    import h5py

    try:
        import hdf5plugin  # noqa: F401  (importing registers the filters)
    except ImportError:
        pass
    return h5py


def _missing_filters(dset) -> list[str]:
    """Names of the filters ``dset`` needs that this HDF5 library cannot decode, with
    how to get each."""
    import h5py

    missing = []
    try:
        plist = dset.id.get_create_plist()
        for i in range(plist.get_nfilters()):
            code = plist.get_filter(i)[0]
            if not h5py.h5z.filter_avail(code):
                name, hint = HDF5_FILTERS.get(code, (f"filter {code}", "install its HDF5 plugin"))
                missing.append(f"HDF5 filter {code} ({name}): {hint}")
    except Exception:  # pragma: no cover - property lists of odd files
        pass
    return missing


def _open(path):
    h5py = _import_h5py()

    with open(path, "rb") as fh:
        head = fh.read(8)
    if head != HDF5_SIGNATURE:
        raise ValueError(f"{path} is not an HDF5 file (its first bytes are {head!r})")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path}: HDF5 file is truncated or corrupt ({err})") from None


@contextlib.contextmanager
def _reading(path):
    """The open file; what h5py raises on a damaged file while it is read (KeyError
    'Unable to synchronously open object', RuntimeError 'bad heap free list', OSError)
    becomes the readers' ValueError naming the file."""
    with _open(path) as f:
        try:
            yield f
        except (KeyError, RuntimeError, OSError) as err:
            raise ValueError(f"{path}: HDF5 file is damaged or truncated ({err})") from None


def _read_dataset(f, name, path, sl=slice(None), datasets=None):
    """``f[name][sl]`` (the dataset object from ``datasets`` when given: h5py's name
    lookups cost ~0.1 ms each), with errors that name the missing filter or dataset."""
    try:
        return (datasets[name] if datasets else f[name])[sl]
    except KeyError:
        raise ValueError(f"{path}: missing dataset /{name}; found {_listing(f)}") from None
    except OSError as err:
        missing = _missing_filters(f[name])
        if missing:
            raise ValueError(f"{path}: /{name} is compressed with {'; '.join(missing)}") from None
        raise ValueError(f"{path}: cannot read /{name}, truncated or corrupt ({err})") from None


def _listing(f) -> list[str]:
    """The object names of ``f`` for error messages (those found before a damaged
    structure stops the walk, then ``"..."``)."""
    names: list[str] = []
    try:
        f.visit(names.append)
    except Exception:  # h5py raises RuntimeError on a corrupt B-tree or heap
        names.append("... (the rest of the file is unreadable)")
    return names


def _require_dataset(obj, name, path):
    """``obj`` when it is an HDF5 dataset, else a ValueError naming what it is."""
    import h5py

    if not isinstance(obj, h5py.Dataset):
        raise ValueError(f"{path}: /{name} must be a dataset, is a {type(obj).__name__}")
    return obj


def _check_lengths(f, names, path, datasets=None) -> int:
    """The common length of the 1-D datasets ``names`` (their objects go into ``datasets``)."""
    lengths = {}
    for name in names:
        dset = f.get(name)
        if dset is None:
            raise ValueError(f"{path}: missing dataset /{name}; found {_listing(f)}")
        _require_dataset(dset, name, path)
        if datasets is not None:
            datasets[name] = dset
        if dset.ndim != 1:
            raise ValueError(f"{path}: /{name} must be 1-D, has shape {dset.shape}")
        lengths[name] = dset.shape[0]
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path}: event datasets have unequal lengths {lengths}")
    return next(iter(lengths.values()))


def read_hdf5(path, *, sensor_size=None, sort=False, t_range_us=None, **options) -> EventFile:
    """Read an HDF5 event file of any layout of the module docstring (detected).

    The layout is told from the file's structure (:func:`hdf5_layout`): a
    flash_jax event file, DSEC, ``/raw_events`` or Prophesee Metavision
    ``/CD/events``; any other file is refused with the groups and datasets
    it holds and the layouts supported.

    Args:
      path: the ``.h5``/``.hdf5`` file.
      sensor_size: ``(width, height)``; for a flash_jax or Metavision file
        it must equal the stored one (or be None), for DSEC and
        ``raw_events`` it is required.
      sort: sort unsorted timestamps instead of raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1`` (exact
        bounds, see :func:`flash_jax.load_events`).
      **options: ``apply_t_offset=`` for DSEC files (:func:`read_dsec_hdf5`),
        ``time_unit=`` for ``raw_events`` files (:func:`read_raw_events_hdf5`).

    Returns:
      An :class:`EventFile`; ``metadata["format"]`` names the layout
      (``flash-hdf5``, ``dsec-hdf5``, ``raw-events-hdf5``, ``metavision-hdf5``).

    Raises:
      FileNotFoundError, ValueError (not HDF5, unknown layout, truncated,
      missing datasets, newer format version, a compression filter that
      cannot be loaded (named, e.g. Prophesee's ECF plugin), invalid events),
      TypeError (options of another layout).
    """
    path = check_path(path)
    with _reading(path) as f:
        layout = hdf5_layout(f, path)
        if layout == "flash":
            if options:
                raise TypeError(f"unexpected options for a flash_jax HDF5 file: {sorted(options)}")
            return _read_flash(f, path, sensor_size, sort, t_range_us)
    if layout == "dsec":
        return read_dsec_hdf5(
            path, sensor_size=sensor_size, sort=sort, t_range_us=t_range_us, **options
        )
    reader = read_raw_events_hdf5 if layout == "raw_events" else read_metavision_hdf5
    return reader(path, sensor_size=sensor_size, sort=sort, t_range_us=t_range_us, **options)


def _read_flash(f, path, sensor_size, sort, t_range_us) -> EventFile:
    """The flash_jax layout from the open file ``f``."""
    fmt = _attr_text(f.attrs.get("format"))
    version, size = _flash_header(f, fmt, sensor_size, path)
    names = [f"events/{c}" for c in "txyp"]
    dsets: dict = {}
    n = _check_lengths(f, names, path, dsets)
    t0, t1 = check_t_range(t_range_us)
    t = _read_dataset(f, "events/t", path, datasets=dsets)
    sl = slice(None)
    if (t0 is not None or t1 is not None) and not sort and n:
        # Sorted on disk (checked below): slice the other columns.
        lo = 0 if t0 is None else int(np.searchsorted(t, t0, side="left"))
        hi = n if t1 is None else int(np.searchsorted(t, t1, side="left"))
        if np.all(t[1:] >= t[:-1]):
            sl = slice(lo, max(lo, hi))
            t = t[sl]
    x, y, p = (_read_dataset(f, f"events/{c}", path, sl, dsets) for c in "xyp")
    attrs = {k: _plain(v) for k, v in f.attrs.items() if k not in _RESERVED_ATTRS}
    events = finish(t, x, y, p, sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    meta = {"format": "flash-hdf5", "path": str(path), "format_version": version, "attrs": attrs}
    return EventFile(events, size, meta)


#: The HDF5 event layouts :func:`read_hdf5` reads, as its errors describe them.
LAYOUTS = (
    "flash_jax event file (root attribute format='flash_jax.events', /events/{t,x,y,p})",
    "DSEC (/events/{x,y,t,p} in us, optional /t_offset and /ms_to_idx)",
    "raw_events (/raw_events/{t,x,y,p}, t in seconds as floats)",
    "Prophesee Metavision HDF5 (/CD/events compound records x, y, p, t in us)",
)


def _attr_text(value):
    """A string attribute as str (h5py returns bytes for fixed-length strings)."""
    if isinstance(value, bytes | np.bytes_):
        return value.decode("utf-8", "replace")
    return value


def hdf5_layout(f, path) -> str:
    """The event layout of the open HDF5 file ``f``: ``"flash"``, ``"dsec"``,
    ``"raw_events"`` or ``"metavision"``.

    Told from the structure, in this order: a root ``format`` attribute equal
    to ``"flash_jax.events"``; a ``/CD/events`` dataset (Prophesee Metavision,
    whose root ``format`` attribute names its codec, e.g. ``"ECF"``); a
    ``/raw_events`` group; an ``/events`` group without flash_jax attributes
    (DSEC).

    Raises:
      ValueError: none of these, naming the groups and datasets found and
        :data:`LAYOUTS`; or a ``format`` attribute that names another format
        beside an ``/events`` group.
    """
    import h5py

    fmt = _attr_text(f.attrs.get("format"))
    if fmt == FORMAT_NAME:
        return "flash"
    cd = f.get("CD")
    if isinstance(cd, h5py.Group) and "events" in cd:
        return "metavision"
    if "raw_events" in f:
        return "raw_events"
    if "events" in f and fmt is None and "sensor_width" not in f.attrs:
        return "dsec"
    if "events" in f:
        return "flash"  # flash_jax attributes or an /events group: _flash_header names the fault
    raise ValueError(
        f"{path}: no event layout flash_jax reads: the file holds {_listing(f) or 'nothing'}"
        f"{'' if fmt is None else f' (root attribute format={fmt!r})'}; supported HDF5 "
        f"layouts: {'; '.join(LAYOUTS)}"
    )


def _flash_header(f, fmt, sensor_size, path):
    """(format_version, sensor size) of a flash_jax event file, checked."""
    if fmt != FORMAT_NAME:
        raise ValueError(
            f"{path}: not a flash_jax event file (format attribute {fmt!r}, expected "
            f"{FORMAT_NAME!r}) nor another supported layout; the file holds {_listing(f)}; "
            f"supported HDF5 layouts: {'; '.join(LAYOUTS)}"
        )
    version = int(f.attrs.get("format_version", -1))
    if not 1 <= version <= FORMAT_VERSION:
        raise ValueError(
            f"{path}: format_version {version} is not supported (this flash_jax "
            f"reads versions 1..{FORMAT_VERSION})"
        )
    declared = (int(f.attrs["sensor_width"]), int(f.attrs["sensor_height"]))
    return version, resolve_sensor_size(sensor_size, declared, fmt="flash_jax HDF5", path=path)


def _plain(value):
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_dsec_hdf5(
    path, *, sensor_size=None, sort=False, t_range_us=None, apply_t_offset=True
) -> EventFile:
    """Read a DSEC-style HDF5 event file (layout in the module docstring).

    A time range is pushed down with ``ms_to_idx``: only the slice between
    the millisecond indices around ``t_range_us`` is read, and the index
    entries used are checked against the timestamps.

    Args:
      path: the file.
      sensor_size: ``(width, height)``, required (DSEC cameras: ``(640, 480)``).
      sort: sort unsorted timestamps instead of raising.
      t_range_us: optional ``(t0, t1)`` µs on the returned clock (absolute
        when ``apply_t_offset``), keeps ``t0 <= t < t1``.
      apply_t_offset: add ``/t_offset`` to the timestamps.

    Returns:
      An :class:`EventFile`; ``metadata["t_offset_us"]`` holds the offset.
    """
    path = check_path(path)
    check_bool("apply_t_offset", apply_t_offset)
    size = resolve_sensor_size(sensor_size, None, fmt="DSEC HDF5", path=path)
    t0, t1 = check_t_range(t_range_us)
    with _reading(path) as f:
        names = [f"events/{c}" for c in "xytp"]
        dsets: dict = {}
        n = _check_lengths(f, names, path, dsets)
        offset = _t_offset(f, path)
        shift = offset if apply_t_offset else 0
        lo, hi = 0, n
        pushed = False
        if "ms_to_idx" in f and not sort and (t0 is not None or t1 is not None) and n:
            ms_to_idx = np.asarray(
                _require_dataset(f["ms_to_idx"], "ms_to_idx", path)[()], dtype=np.int64
            )
            tds = f["events/t"]
            if t0 is not None:
                k = int(np.clip((t0 - shift) // 1000, 0, len(ms_to_idx) - 1))
                lo = _checked_index(ms_to_idx, k, tds, n, path)
            if t1 is not None:
                k = -(-(t1 - shift) // 1000)
                if k < 0:
                    hi = 0
                elif k < len(ms_to_idx):
                    hi = _checked_index(ms_to_idx, k, tds, n, path)
            hi = max(lo, hi)
            pushed = True
        sl = slice(lo, hi)
        t, x, y, p = (_read_dataset(f, f"events/{c}", path, sl, dsets) for c in "txyp")
    t = np.asarray(t)
    if t.size and not np.issubdtype(t.dtype, np.integer):
        t = t.astype(np.float64)
    if shift:
        if not np.issubdtype(t.dtype, np.integer):
            raise TypeError(f"{path}: /events/t must hold integers, has dtype {t.dtype}")
        if t.size and int(t.max()) + shift > np.iinfo(np.int64).max:
            raise ValueError(f"{path}: /events/t + /t_offset overflows int64 microseconds")
    # The offset is added while the records are written (same order; no int64 temporary).
    events = finish(
        t, x, y, p, sensor_size=size, sort=sort, t_range_us=None, path=path, t_offset=shift
    )
    if t_range_us is not None:
        t0r, t1r = check_t_range(t_range_us)
        events = events_between(events, t0r, t1r).copy()
    meta = {
        "format": "dsec-hdf5",
        "path": str(path),
        "t_offset_us": offset,
        "t_offset_applied": bool(apply_t_offset),
        "read_slice": (lo, hi) if pushed else None,
    }
    return EventFile(events, size, meta)


def _t_offset(f, path) -> int:
    """/t_offset as int µs (0 when absent); any non-integer value is an error naming it."""
    if "t_offset" not in f:
        return 0
    value = np.asarray(_require_dataset(f["t_offset"], "t_offset", path)[()])
    if value.size != 1 or value.dtype.kind not in "iu":
        raise ValueError(
            f"{path}: /t_offset must be one integer (µs), got {value!r} of dtype {value.dtype}"
        )
    return int(value.reshape(()))


def _checked_index(ms_to_idx, k, tds, n, path) -> int:
    """ms_to_idx[k], verified: t[i-1] < k*1000 <= t[i]."""
    i = int(ms_to_idx[k])
    bound = k * 1000
    ok = 0 <= i <= n
    if ok and i < n:
        ok = int(tds[i]) >= bound
    if ok and i > 0:
        ok = int(tds[i - 1]) < bound
    if not ok:
        raise ValueError(
            f"{path}: ms_to_idx[{k}] = {i} is inconsistent with /events/t "
            f"(need t[i-1] < {bound} <= t[i])"
        )
    return i


def read_raw_events_hdf5(
    path, *, sensor_size=None, sort=False, t_range_us=None, time_unit=None
) -> EventFile:
    """Read an HDF5 file of the ``raw_events`` layout (module docstring).

    ``/raw_events/t`` in seconds as floats (the layout's convention) is
    converted to integer µs by rounding each exact float value to the nearest
    microsecond, ties to even (:func:`flash_jax.readers._common.time_to_us`
    states why and how; truncation would put events one µs early).

    Args:
      path: the file.
      sensor_size: ``(width, height)``, required (the layout does not record it).
      sort: sort unsorted timestamps instead of raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1`` (exact).
      time_unit: the unit of ``/raw_events/t``: ``"s"``, ``"ms"`` or ``"us"``;
        None = seconds for floating ``t``. Integer ``t`` has no unit by
        convention, so it needs ``time_unit=`` (no guess).

    Returns:
      An :class:`EventFile`; ``metadata["time_unit"]`` is the unit used.

    Raises:
      FileNotFoundError; ValueError (not this layout, missing or unequal
      datasets, integer ``t`` without ``time_unit``, non-finite times, a
      compression filter that cannot be loaded, invalid events).
    """
    return _read_layout(path, "raw_events", sensor_size, sort, t_range_us, time_unit)


def read_metavision_hdf5(path, *, sensor_size=None, sort=False, t_range_us=None) -> EventFile:
    """Read a Prophesee Metavision HDF5 event file (``/CD/events``, module docstring).

    The sensor size comes from the root ``geometry`` attribute
    (``"1280x720"``). Files written by the Metavision SDK compress
    ``/CD/events`` with Prophesee's ECF codec (HDF5 filter 36559 = 0x8ECF):
    reading them needs Prophesee's ``hdf5_ecf`` plugin, found by HDF5 through
    ``HDF5_PLUGIN_PATH``; when it cannot be loaded the ValueError says so and
    names the plugin. Uncompressed files and files with filters this HDF5
    has (gzip, the hdf5plugin filters) are read directly.

    Args:
      path: the file.
      sensor_size: ``(width, height)``; must match ``geometry`` when the file
        has it, required when it does not.
      sort: sort unsorted timestamps instead of raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1`` (exact);
        reading stops at the first slice past ``t1`` in a sorted file.

    Returns:
      An :class:`EventFile`; ``metadata["attrs"]`` holds the root attributes
      (``format``, ``generation``, ``serial_number``, ...).

    Raises:
      FileNotFoundError; ValueError (not this layout, records without the
      fields x, y, p, t, a bad ``geometry``, the ECF plugin or another filter
      missing, invalid events).
    """
    return _read_layout(path, "metavision", sensor_size, sort, t_range_us, None)


_SLICE_EVENTS = 1 << 20  # rows per slice when a layout is read slice by slice


def _read_layout(path, layout, sensor_size, sort, t_range_us, time_unit) -> EventFile:
    """The raw_events / Metavision layouts: slices through a ChunkAssembler, then joined."""
    path = check_path(path)
    check_t_range(t_range_us)
    with _reading(path) as f:
        found = hdf5_layout(f, path)
        if found != layout:
            raise ValueError(f"{path}: expected the {layout} HDF5 layout, found the {found} layout")
        size, meta = _layout_header(f, layout, sensor_size, path, time_unit)
        assembler = ChunkAssembler(sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
        chunks = []
        for columns in _layout_slices(f, layout, path, _SLICE_EVENTS, meta.get("time_unit")):
            chunks.append(assembler.add(*columns))
            if assembler.past_end:
                break
    events = ChunkAssembler.concatenate(chunks, sort=sort, path=path)
    return EventFile(events, size, meta | {"path": str(path)})


def _layout_header(f, layout, sensor_size, path, time_unit):
    """(sensor size, metadata) of a raw_events or Metavision file."""
    if layout == "raw_events":
        group = f["raw_events"]
        import h5py

        if not isinstance(group, h5py.Group):
            raise ValueError(f"{path}: /raw_events must be a group, is a {type(group).__name__}")
        unit = _raw_events_unit(f, time_unit, path)
        size = resolve_sensor_size(sensor_size, None, fmt="raw_events HDF5", path=path)
        meta = {"format": "raw-events-hdf5", "time_unit": unit}
        if unit != "us" or f["raw_events/t"].dtype.kind == "f":
            meta["time_rounding"] = "nearest microsecond, ties to even"
        return size, meta
    if time_unit is not None:
        raise TypeError("time_unit= is an option of raw_events HDF5 files only")
    size = resolve_sensor_size(
        sensor_size, _geometry(f, path), fmt="Prophesee Metavision HDF5", path=path
    )
    attrs = {k: _plain(v) for k, v in f.attrs.items()}
    return size, {"format": "metavision-hdf5", "attrs": attrs}


def _raw_events_unit(f, time_unit, path) -> str:
    dset = f.get("raw_events/t")
    if dset is None:
        raise ValueError(f"{path}: missing dataset /raw_events/t; found {_listing(f)}")
    kind = _require_dataset(dset, "raw_events/t", path).dtype.kind
    if time_unit is not None:
        if time_unit not in US_PER_UNIT:
            raise ValueError(
                f"time_unit must be one of {tuple(US_PER_UNIT)} or None, got {time_unit!r}"
            )
        return time_unit
    if kind == "f":
        return "s"
    raise ValueError(
        f"{path}: /raw_events/t holds {dset.dtype} values, but the raw_events layout stores "
        "seconds as floats, so their unit is unknown: pass time_unit='us', 'ms' or 's'"
    )


def _geometry(f, path):
    """The root ``geometry`` attribute ``"WIDTHxHEIGHT"`` as a pair, or None."""
    value = _attr_text(f.attrs.get("geometry"))
    if value is None:
        return None
    match = re.fullmatch(r"\s*(\d{1,6})\s*[xX]\s*(\d{1,6})\s*", str(value))
    if match is None:
        raise ValueError(f"{path}: root attribute geometry={value!r} is not 'WIDTHxHEIGHT'")
    return int(match[1]), int(match[2])


_CD_FIELDS = ("x", "y", "p", "t")


def _layout_slices(f, layout, path, rows, time_unit):
    """(t µs, x, y, p) column slices of a raw_events or Metavision file, in file order."""
    if layout == "raw_events":
        names = [f"raw_events/{c}" for c in "txyp"]
        dsets: dict = {}
        n = _check_lengths(f, names, path, dsets)
        for start in range(0, n, rows):
            sl = slice(start, min(n, start + rows))
            t, x, y, p = (_read_dataset(f, name, path, sl, dsets) for name in names)
            yield time_to_us(t, time_unit, name=f"{path}: /raw_events/t"), x, y, p
        return
    dset = _require_dataset(f["CD/events"], "CD/events", path)
    fields = dset.dtype.names or ()
    if dset.ndim != 1 or any(c not in fields for c in _CD_FIELDS):
        raise ValueError(
            f"{path}: /CD/events must be 1-D compound records with fields {_CD_FIELDS}, has "
            f"shape {dset.shape} and fields {fields or dset.dtype}"
        )
    n = dset.shape[0]
    for start in range(0, n, rows):
        rec = _read_dataset(f, "CD/events", path, slice(start, min(n, start + rows)))
        yield rec["t"], rec["x"], rec["y"], rec["p"]


def _bisect(dset, value, lo, hi) -> int:
    """First index in [lo, hi) of a sorted on-disk dataset with ``dset[i] >= value``."""
    while lo < hi:
        mid = (lo + hi) // 2
        if int(dset[mid]) < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


def iter_hdf5(
    path,
    *,
    dsec=None,
    sensor_size=None,
    sort=False,
    t_range_us=None,
    apply_t_offset=True,
    time_unit=None,
    chunk_events: int = 1 << 20,
):
    """Yield validated chunks of an HDF5 event file of any layout, read slice by slice.

    Memory: one slice of ``chunk_events`` rows per dataset. For the flash_jax
    and DSEC layouts a time range is located by binary search on
    ``/events/t`` (O(log n) single reads), which assumes the file is sorted
    outside the range; inside it order is checked. ``raw_events`` and
    Metavision files are read from the start and stop at the first slice past
    ``t1`` (their times need conversion / live in records).

    Args:
      path: the file.
      dsec: True for the DSEC layout, False for flash_jax, None to detect
        (:func:`hdf5_layout`, all four layouts).
      sensor_size, sort, t_range_us: as :func:`read_hdf5`.
      apply_t_offset: DSEC only, add ``/t_offset``.
      time_unit: ``raw_events`` only, see :func:`read_raw_events_hdf5`.
      chunk_events: rows per slice.
    """
    path = check_path(path)
    t0, t1 = check_t_range(t_range_us)
    with _reading(path) as f:
        fmt = _attr_text(f.attrs.get("format"))
        layout = hdf5_layout(f, path) if dsec is None else ("dsec" if dsec else "flash")
        if layout in ("raw_events", "metavision"):
            size, meta = _layout_header(f, layout, sensor_size, path, time_unit)
            assembler = ChunkAssembler(
                sensor_size=size, sort=sort, t_range_us=t_range_us, path=path
            )
            for columns in _layout_slices(f, layout, path, chunk_events, meta.get("time_unit")):
                chunk = assembler.add(*columns)
                if len(chunk):
                    yield chunk
                if assembler.past_end:
                    return
            return
        if time_unit is not None:
            raise TypeError("time_unit= is an option of raw_events HDF5 files only")
        if layout == "dsec":
            size = resolve_sensor_size(sensor_size, None, fmt="DSEC HDF5", path=path)
            names = [f"events/{c}" for c in "xytp"]
            shift = _t_offset(f, path) if apply_t_offset else 0
        else:
            _, size = _flash_header(f, fmt, sensor_size, path)
            names = [f"events/{c}" for c in "txyp"]
            shift = 0
        dsets: dict = {}
        n = _check_lengths(f, names, path, dsets)
        tds = dsets["events/t"]
        lo, hi = 0, n
        if n and not sort:
            if t0 is not None:
                lo = _bisect(tds, t0 - shift, 0, n)
            if t1 is not None:
                hi = max(lo, _bisect(tds, t1 - shift, lo, n))
        assembler = ChunkAssembler(sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
        for start in range(lo, hi, chunk_events):
            sl = slice(start, min(hi, start + chunk_events))
            t, x, y, p = (_read_dataset(f, f"events/{c}", path, sl, dsets) for c in "txyp")
            if shift and t.dtype.kind not in "iu":
                raise TypeError(f"{path}: /events/t must hold integers, has dtype {t.dtype}")
            chunk = assembler.add(t, x, y, p, t_offset=shift)
            if len(chunk):
                yield chunk
