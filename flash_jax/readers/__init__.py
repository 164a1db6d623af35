"""Event-file readers: every format in, one event container out.

:func:`load_events` opens any supported file and returns an
:class:`EventFile` (``events``, ``sensor_size``, ``metadata``), where
``events`` is the container of :mod:`flash_jax.events` (``t`` int64 µs,
``x``/``y`` uint16, ``p`` int8 0/1), validated against the sensor size.
:func:`save_events` writes the project's own HDF5 event file.

Formats (``format=`` name -> reader):

=============  =========================================  ===================
``aedat4``     AEDAT4 (DV / DAVIS cameras)                :mod:`.aedat`
``parquet``    tables with columns t, x, y, p             :mod:`.parquet`
``rosbag``     ROS1 bags, dvs_msgs/EventArray             :mod:`.rosbag`
``hdf5``       flash_jax HDF5 or DSEC-style (detected)    :mod:`.hdf5`
``dsec``       DSEC-style HDF5                            :mod:`.hdf5`
``text``       ``t x y p`` lines, t in seconds (UZH)      :mod:`.text`
``npy``/``npz`` numpy structured arrays / t,x,y,p arrays  :mod:`.numpy_files`
=============  =========================================  ===================

Detection: the file's first bytes are checked first (AEDAT4 ``#!AER-DAT4.0``,
HDF5 signature, parquet ``PAR1``, ``#ROSBAG V2.0``, numpy ``\\x93NUMPY``, zip
for ``.npz``), so a file whose extension lies is still read correctly; files
without a known signature fall back to the extension, and text is assumed
only for ``.txt``/``.csv``/``.dat`` or when ``format="text"`` is passed.
A reader asked for a format the content contradicts raises ``ValueError``.

Every reader raises ``FileNotFoundError`` for a missing file and
``ValueError`` (or ``TypeError`` for wrong dtypes) for a wrong format,
missing column/field, truncated or corrupt file, unsorted timestamps (unless
``sort=True``), or coordinates outside the sensor. Formats that do not record
the sensor size (parquet, DSEC, text, npy) need ``sensor_size=``.
"""

from __future__ import annotations

from ._common import EventFile, check_path
from .hdf5 import FORMAT_NAME, FORMAT_VERSION, save_events

__all__ = ["FORMATS", "FORMAT_NAME", "FORMAT_VERSION", "EventFile", "load_events", "save_events"]

FORMATS = ("aedat4", "parquet", "rosbag", "hdf5", "dsec", "text", "npy", "npz")

_SIGNATURES = (
    (b"#!AER-DAT4.0", "aedat4"),
    (b"\x89HDF\r\n\x1a\n", "hdf5"),
    (b"PAR1", "parquet"),
    (b"#ROSBAG V2.0", "rosbag"),
    (b"\x93NUMPY", "npy"),
    (b"PK\x03\x04", "npz"),
    (b"PK\x05\x06", "npz"),
)

_EXTENSIONS = {
    ".aedat4": "aedat4",
    ".parquet": "parquet",
    ".pq": "parquet",
    ".bag": "rosbag",
    ".h5": "hdf5",
    ".hdf5": "hdf5",
    ".txt": "text",
    ".csv": "text",
    ".dat": "text",
    ".npy": "npy",
    ".npz": "npz",
}


def sniff_format(path) -> str:
    """The format of ``path`` from its first bytes, else from its extension.

    Raises:
      FileNotFoundError: missing file.
      ValueError: neither the content nor the extension is recognised.
    """
    path = check_path(path)
    with open(path, "rb") as fh:
        head = fh.read(16)
    for magic, fmt in _SIGNATURES:
        if head.startswith(magic):
            return fmt
    fmt = _EXTENSIONS.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(
            f"cannot tell the format of {path}: no known signature (first bytes {head!r}) "
            f"and unknown extension {path.suffix!r}; pass format= one of {FORMATS}"
        )
    if fmt not in ("text",):
        raise ValueError(
            f"{path} has the extension {path.suffix!r} but does not start with the "
            f"{fmt} signature (first bytes {head!r}): wrong format, truncated or corrupt"
        )
    return fmt


def load_events(
    path, *, format=None, sensor_size=None, sort=False, t_range_us=None, **reader_options
) -> EventFile:
    """Read an event file of any supported format.

    Args:
      path: the file.
      format: one of :data:`FORMATS`, or None to detect it (module docstring).
      sensor_size: ``(width, height)``. None = the size the file declares;
        required for formats that declare none; must match a declared size.
      sort: sort unsorted timestamps (stable) instead of raising.
      t_range_us: optional ``(t0, t1)`` in µs (either may be None): keep
        ``t0 <= t < t1``; pushed down to the read where the format allows
        (parquet row groups, DSEC ``ms_to_idx``).
      **reader_options: format-specific keyword options (see each reader).

    Returns:
      An :class:`EventFile` with ``events`` (:data:`flash_jax.EVENT_DTYPE`,
      sorted by ``t``), ``sensor_size`` and ``metadata`` (``format``,
      ``path``, ...).

    Raises:
      FileNotFoundError: missing file.
      ValueError: unknown/wrong format, corrupt or truncated file, missing
        field, unsorted timestamps with ``sort=False``, coordinates outside
        the sensor, sensor size mismatch.
      ImportError: the optional package for the format is not installed.
    """
    path = check_path(path)
    fmt = sniff_format(path) if format is None else str(format).lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown event format {format!r}; expected one of {FORMATS}")
    common = dict(sensor_size=sensor_size, sort=sort, t_range_us=t_range_us, **reader_options)
    if fmt == "aedat4":
        from .aedat import read_aedat4

        return read_aedat4(path, **common)
    if fmt == "parquet":
        from .parquet import read_parquet

        return read_parquet(path, **common)
    if fmt == "rosbag":
        from .rosbag import read_rosbag

        return read_rosbag(path, **common)
    if fmt == "hdf5":
        from .hdf5 import read_hdf5

        return read_hdf5(path, **common)
    if fmt == "dsec":
        from .hdf5 import read_dsec_hdf5

        return read_dsec_hdf5(path, **common)
    if fmt == "text":
        from .text import read_text

        return read_text(path, **common)
    from .numpy_files import read_numpy

    return read_numpy(path, **common)
