"""Event-file readers: every format in, one event container out.

:func:`load_events` opens any supported file and returns an
:class:`EventFile` (``events``, ``sensor_size``, ``metadata``), where
``events`` is the container of :mod:`flash_jax.events` (``t`` int64 µs,
``x``/``y`` uint16, ``p`` int8 0/1), validated against the sensor size.
:func:`iter_events` yields the same events in chunks, in bounded memory
where the format allows. :func:`save_events` writes the project's own HDF5
event file.

Formats (``format=`` name, what it is, where the sensor size comes from):

===========  =================================================  =========================
``aedat4``   AEDAT4 (DV / DAVIS cameras), :mod:`.aedat`         the event stream's info
``evt``      Prophesee EVT 2.0/3.0 ``.raw``, :mod:`.prophesee`  header, else sensor_size=
``dat``      Prophesee DAT (cd / 2d), :mod:`.prophesee`         header, else sensor_size=
``es``       Event Stream ``.es``, :mod:`.prophesee`            the header
``rosbag``   ROS1/ROS2 bags, dvs_msgs/EventArray or             messages (0x0 ignored),
             event_camera_msgs/EventPacket, :mod:`.rosbag`      else sensor_size=
``hdf5``     HDF5: flash_jax, DSEC, ``raw_events`` (t float     attributes / Metavision
             seconds), Prophesee Metavision ``/CD/events``      ``geometry`` attribute /
             (ECF: Prophesee's hdf5_ecf plugin), :mod:`.hdf5`   sensor_size=
``dsec``     DSEC HDF5 (Blosc: hdf5plugin), :mod:`.hdf5`        sensor_size= (640x480)
``parquet``  columns t, x, y, p, :mod:`.parquet`                sensor_size=
``text``     ``t x y p`` lines or a ``.zip`` of them            ``width height`` line,
             (UZH, rpg_e2vid, µs CSV), :mod:`.text`             else sensor_size=
``npy``      structured array, :mod:`.numpy_files`              sensor_size=
``npz``      ``events`` or t,x,y,p arrays                       a ``sensor_size`` array
===========  =================================================  =========================

A size read from the file is always used; a different ``sensor_size=`` is
an error, and no format falls back to a default size.

Detection (:func:`sniff_format`): the file's first bytes are checked first
(AEDAT4 ``#!AER-DAT4.0``, HDF5 signature, parquet ``PAR1``, ``#ROSBAG
V2.0``, SQLite / MCAP for ROS2, numpy ``\\x93NUMPY``, ``Event Stream``, zip,
and Prophesee ``%`` headers: ``% evt``/``% format EVT`` -> ``evt``, ``% Data
file containing`` -> ``dat``), so a file whose extension lies is still read
correctly; AEDAT 2.0/3.1 (``#!AER-DAT2``/``3``) are named and refused.
Files without a known signature fall back to the extension (text only for
``.txt``/``.csv``). A reader asked for a format the content contradicts
raises ``ValueError``.

Every reader raises ``FileNotFoundError`` for a missing file and
``ValueError`` (or ``TypeError`` for wrong dtypes/argument types) for a wrong
format, missing column/field, truncated or corrupt file, unsorted timestamps
(unless ``sort=True``), or coordinates outside the sensor; ``ImportError``
names the extra to install.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..events import check_bool, check_int
from ._common import (
    ChunkAssembler,
    EventFile,
    check_path,
    check_t_range,
    percent_header_lines,
)
from .hdf5 import FORMAT_NAME, FORMAT_VERSION, save_events

__all__ = [
    "FORMATS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "EventFile",
    "iter_events",
    "load_events",
    "save_events",
    "sniff_format",
]

FORMATS = (
    "aedat4",
    "parquet",
    "rosbag",
    "hdf5",
    "dsec",
    "text",
    "npy",
    "npz",
    "evt",
    "dat",
    "es",
)

_SIGNATURES = (
    (b"#!AER-DAT4.0", "aedat4"),
    (b"\x89HDF\r\n\x1a\n", "hdf5"),
    (b"PAR1", "parquet"),
    (b"#ROSBAG V2.0", "rosbag"),
    (b"SQLite format 3\x00", "rosbag"),
    (b"\x89MCAP", "rosbag"),
    (b"\x93NUMPY", "npy"),
    (b"Event Stream", "es"),
)

_EXTENSIONS = {
    ".aedat4": "aedat4",
    ".parquet": "parquet",
    ".pq": "parquet",
    ".bag": "rosbag",
    ".db3": "rosbag",
    ".mcap": "rosbag",
    ".h5": "hdf5",
    ".hdf5": "hdf5",
    ".txt": "text",
    ".csv": "text",
    ".npy": "npy",
    ".npz": "npz",
    ".zip": "text",
    ".raw": "evt",
    ".dat": "text",  # Prophesee DAT files start with a '%' header (sniffed above)
    ".es": "es",
}

#: Formats that are recognised by their header but not read, with what reads them.
UNSUPPORTED = {
    b"#!AER-DAT2": "AEDAT 2.0 (jAER, e.g. DVS128 Gesture)",
    b"#!AER-DAT3": "AEDAT 3.1 (cAER / jAER)",
}
_UNSUPPORTED_ADVICE = (
    "no maintained Python decoder for it is a dependency here; convert it to AEDAT4 "
    "(e.g. with DV's file converter) or decode it with a jAER-compatible reader and pass "
    "the arrays to flash_jax.make_events"
)


def sniff_format(path) -> str:
    """The format of ``path`` from its first bytes, else from its extension.

    Recognised contents: AEDAT4, HDF5, parquet, ROS1 bag, ROS2 bag (SQLite
    ``.db3`` / ``.mcap``), ``.npy``, zip (``.npz`` arrays or a zipped text
    file as rpg_e2vid writes), Event Stream (``Event Stream``), Prophesee
    ``.raw`` (a ``%`` header with ``% evt 2.0``/``% evt 3.0`` or ``% format
    EVT2``/``EVT3``; any ``%`` header in a ``.raw`` file) and DAT (``% Data
    file containing ...``, or any ``%`` header in a ``.dat`` file; a ``.dat``
    without one is read as text); AEDAT 2/3 are named and refused.

    Raises:
      FileNotFoundError: missing file.
      ValueError: the content or extension is not recognised, or the format
        is recognised but not supported (naming it and what reads it).
    """
    path = check_path(path)
    with open(path, "rb") as fh:
        head = fh.read(4096)
    for magic, fmt in _SIGNATURES:
        if head.startswith(magic):
            return fmt
    for magic, name in UNSUPPORTED.items():
        if head.startswith(magic):
            raise ValueError(
                f"{path} is an {name} file, which flash_jax does not read: {_UNSUPPORTED_ADVICE}"
            )
    ext = path.suffix.lower()
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return "npz" if ext == ".npz" or _zip_holds_npy(path) else "text"
    if head.startswith(b"%"):
        lines = percent_header_lines(head)
        if any(ln.startswith("% evt ") or ln.startswith("% format evt") for ln in lines):
            return "evt"
        if any(ln.startswith("% data file containing") for ln in lines):
            return "dat"
        if ext in (".raw", ".dat"):
            return {".raw": "evt", ".dat": "dat"}[ext]
        raise ValueError(
            f"{path}: a '%' header ({lines[:3]}) that names neither a Prophesee EVT format "
            f"(% evt / % format) nor DAT (% Data file containing); pass format='evt' or 'dat'"
        )
    fmt = _EXTENSIONS.get(ext)
    if fmt is None:
        raise ValueError(
            f"cannot tell the format of {path}: no known signature (first bytes {head[:16]!r}) "
            f"and unknown extension {path.suffix!r}; pass format= one of {FORMATS}"
        )
    if fmt != "text" and not (fmt == "evt" and ext == ".raw"):
        raise ValueError(
            f"{path} has the extension {path.suffix!r} but does not start with the "
            f"{fmt} signature (first bytes {head[:16]!r}): wrong format, truncated or corrupt"
        )
    return fmt


def _zip_holds_npy(path) -> bool:
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except zipfile.BadZipFile:
        return True  # let the npz reader report the corruption
    return bool(names) and all(n.endswith(".npy") for n in names)


def _reader(fmt):
    """The reader function for a format name and the options it takes beyond the common ones."""
    if fmt == "aedat4":
        from .aedat import read_aedat4

        return read_aedat4
    if fmt == "parquet":
        from .parquet import read_parquet

        return read_parquet
    if fmt == "rosbag":
        from .rosbag import read_rosbag

        return read_rosbag
    if fmt == "hdf5":
        from .hdf5 import read_hdf5

        return read_hdf5
    if fmt == "dsec":
        from .hdf5 import read_dsec_hdf5

        return read_dsec_hdf5
    if fmt == "text":
        from .text import read_text

        return read_text
    if fmt in ("evt", "dat", "es"):
        from functools import partial

        from .prophesee import read_prophesee

        return partial(read_prophesee, format=fmt)
    from .numpy_files import read_numpy

    return read_numpy


def _path_and_format(path, format):
    """The checked path and its format; a ROS2 bag may be its folder."""
    folder = Path(os.fspath(path))
    if folder.is_dir() and (folder / "metadata.yaml").exists():
        if format is not None and format != "rosbag":
            raise ValueError(f"{folder} is a ROS2 bag folder, not format={format!r}")
        return folder, "rosbag"
    path = check_path(path)
    return path, _format_of(path, format)


def _format_of(path, format) -> str:
    if format is None:
        return sniff_format(path)
    if not isinstance(format, str):
        raise TypeError(f"format must be a string, one of {FORMATS}, got {format!r}")
    fmt = format.lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown event format {format!r}; expected one of {FORMATS}")
    return fmt


def load_events(
    path, *, format=None, sensor_size=None, sort=False, t_range_us=None, **reader_options
) -> EventFile:
    """Read an event file of any supported format.

    Where the sensor size comes from, per format (the file's size is always
    preferred; no format has a default):

    * ``aedat4``: the event stream's width/height.
    * ``evt`` (``.raw``): the ``% format``/``% geometry`` header line; Gen3
      headers have none, then ``sensor_size=`` is required.
    * ``dat``: the ``% Width``/``% Height`` header lines, else ``sensor_size=``.
    * ``es``: the Event Stream header.
    * ``rosbag``: the messages' width/height (messages declaring 0x0 are
      ignored; if all do, ``sensor_size=`` is required).
    * ``hdf5`` (flash_jax): the ``sensor_width``/``sensor_height`` attributes;
      Prophesee Metavision HDF5: the ``geometry`` attribute; ``raw_events``
      HDF5: not recorded, ``sensor_size=`` is required.
    * ``dsec``, ``parquet``, ``npy``: not recorded; ``sensor_size=`` is required.
    * ``text``: a ``width height`` first line, else ``sensor_size=``.
    * ``npz``: an integer ``sensor_size`` array, else ``sensor_size=``.

    Args:
      path: the file (a ROS2 bag may also be its folder).
      format: one of :data:`FORMATS`, or None to detect it (module docstring).
      sensor_size: ``(width, height)`` integers. None = the size the file
        declares; required for formats that declare none; must match a
        declared size.
      sort: sort unsorted timestamps (stable) instead of raising (a bool).
      t_range_us: optional ``(t0, t1)`` in µs (either may be None): keep
        ``t0 <= t < t1`` on the exact value of each bound, i.e. ``t >=
        ceil(t0)`` and ``t < ceil(t1)`` for the integer timestamps (so an
        event at 950 is dropped by ``t0 = 950.7``); ints, floats, numpy
        scalars, Fraction and Decimal are taken exactly (no float round
        trip), bounds beyond int64 keep all or nothing; NaN/infinity raise
        ValueError, strings/bools/complex raise TypeError. The same rule in
        every format and in :func:`iter_events`. Pushed down to the read
        where the format allows (parquet row groups, DSEC ``ms_to_idx``,
        AEDAT4/faery decoding stops past ``t1``).
      **reader_options: format-specific keyword options (``time_unit=`` and
        ``chunk_lines=`` for text, ``topic=`` for bags, ``evt_version=`` for
        ``.raw``, ``stream_id=`` for AEDAT4, ``columns=`` for parquet,
        ``apply_t_offset=`` for DSEC, ``time_unit=`` for ``raw_events`` HDF5).

    Returns:
      An :class:`EventFile` with ``events`` (:data:`flash_jax.EVENT_DTYPE`,
      sorted by ``t``), ``sensor_size`` and ``metadata`` (``format``,
      ``path``, ...).

    Raises:
      FileNotFoundError: missing file.
      ValueError: unknown/wrong/unsupported format, corrupt or truncated
        file, missing field, unsorted timestamps with ``sort=False``,
        coordinates outside the sensor, sensor size mismatch or missing.
      TypeError: arguments of the wrong type (``sort=1``, ``sensor_size=(346.7, 260)``).
      ImportError: the optional package for the format is not installed.
    """
    path, fmt = _path_and_format(path, format)
    check_bool("sort", sort)
    return _reader(fmt)(
        path, sensor_size=sensor_size, sort=sort, t_range_us=t_range_us, **reader_options
    )


def _streaming(fmt):
    """The chunk generator of a format that streams, else None (load, then slice)."""
    if fmt == "aedat4":
        from .aedat import iter_aedat4

        return iter_aedat4
    if fmt == "parquet":
        from .parquet import iter_parquet

        return iter_parquet
    if fmt in ("evt", "dat", "es"):
        from functools import partial

        from .prophesee import iter_prophesee

        return partial(iter_prophesee, format=fmt)
    if fmt in ("hdf5", "dsec"):
        from functools import partial

        from .hdf5 import iter_hdf5

        return partial(iter_hdf5, dsec=True if fmt == "dsec" else None)
    if fmt == "text":
        from .text import iter_text

        return iter_text
    if fmt == "npy":
        from .numpy_files import iter_npy

        return iter_npy
    return None


def iter_events(
    path,
    *,
    chunk_events: int = 1_000_000,
    format=None,
    sensor_size=None,
    sort=False,
    t_range_us=None,
    **reader_options,
):
    """Yield the events of a file in chunks, in bounded memory where the format allows.

    Concatenating the chunks gives exactly ``load_events(path, ...).events``
    with the same arguments (tested per format). Every chunk except the last
    has exactly ``chunk_events`` events; an empty file yields nothing.

    How each format streams (memory beyond the current chunk):

    * ``aedat4``: one AEDAT4 packet at a time (``aedat`` decoder).
    * ``parquet``: one row group at a time.
    * ``hdf5`` / ``dsec``: ``chunk_events`` rows sliced from the datasets;
      a time range is found by binary search on ``/events/t`` (or DSEC's
      ``ms_to_idx``), which assumes the file is sorted outside the range.
    * ``evt`` / ``dat`` / ``es``: one faery chunk at a time.
    * ``text``: ``chunk_lines`` lines at a time.
    * ``npy``: memory-mapped slices.
    * ``npz``, ``rosbag``: the whole file is loaded, then sliced (compressed
      archives and bags are not indexed by event).
    * any format with ``sort=True``: loaded, sorted, then sliced.

    Order across chunk boundaries is checked as in :func:`load_events`, so an
    unsorted file raises when the first out-of-order event is reached (after
    the chunks before it were yielded).

    Args:
      path: the file.
      chunk_events: events per yielded chunk, a positive integer.
      format, sensor_size, sort, t_range_us, **reader_options: as :func:`load_events`.

    Returns:
      A generator of :data:`flash_jax.EVENT_DTYPE` arrays (each owns its memory).

    Raises:
      As :func:`load_events`; argument errors (bad ``chunk_events``, format,
      ``t_range_us``, missing file) are raised at the call, not at the first
      ``next``.
    """
    chunk_events = check_int("chunk_events", chunk_events, minimum=1)
    path, fmt = _path_and_format(path, format)
    check_bool("sort", sort)
    check_t_range(t_range_us)
    stream = None if sort else _streaming(fmt)
    kwargs = dict(sensor_size=sensor_size, sort=sort, t_range_us=t_range_us, **reader_options)
    if stream is None:
        return _slices(_reader(fmt)(path, **kwargs).events, chunk_events)
    return _rechunk(stream(path, **kwargs), chunk_events)


def _slices(events, chunk_events):
    for start in range(0, len(events), chunk_events):
        yield events[start : start + chunk_events].copy()


def _rechunk(chunks, chunk_events):
    """Regroup validated chunks into pieces of exactly ``chunk_events`` (last may be short)."""
    pending: list = []
    held = 0
    for chunk in chunks:
        while len(chunk):
            take = min(len(chunk), chunk_events - held)
            pending.append(chunk[:take])
            held += take
            chunk = chunk[take:]
            if held == chunk_events:
                yield _join(pending)
                pending, held = [], 0
    if held:
        yield _join(pending)


def _join(pieces):
    """One array owning its memory (a copy even of a single view: the caller may keep it)."""
    return ChunkAssembler.concatenate(pieces, sort=False, path=None)
