"""The reference database's HDF5 file format: one writer, one reader.

``format = "flash_jax.reference_database"``, ``format_version = 1``; the
layout and the integrity checks are in :func:`write_database`. Files are
written atomically (a temporary file renamed over the destination); every
field is checked on reading, before anything is allocated or trusted.
:class:`flash_jax.ReferenceDatabase` saves and loads through this module.
"""

from __future__ import annotations

import contextlib
from fractions import Fraction
from pathlib import Path

import numpy as np

from .atomic import atomic_hdf5
from .frames import FrameConfig
from .limits import check_allocation

__all__ = [
    "DATABASE_FORMAT",
    "DATABASE_FORMAT_VERSION",
    "check_metadata",
    "check_row_range",
    "database_size",
    "read_database",
    "write_database",
]

DATABASE_FORMAT = "flash_jax.reference_database"
DATABASE_FORMAT_VERSION = 1


def write_database(db, path) -> Path:
    """Write the :class:`~flash_jax.ReferenceDatabase` ``db`` to HDF5 at ``path``, atomically.

    Layout::

        /packed     uint32  (n, n_words)
        /popcounts  int32   (n,)
        /times_us   float64 (n,)
        /positions  float64 (n, d)   optional, attr kind
        attrs: format, format_version, sensor_width, sensor_height,
               frame_width, frame_height, window_us_numerator,
               window_us_denominator, n_frames, integrity, meta_<key>...

    String attributes are fixed-length UTF-8, stored in the attribute
    messages (not HDF5's global heap, which has no checksum); files with
    variable-length strings (written before) read the same.

    Integrity: every dataset carries HDF5's Fletcher-32 checksum filter
    (verified on every read of a chunk), the attributes a SHA-256 digest
    (``attributes_sha256``, over every other attribute, string values
    included), and the file uses the HDF5 1.8 object-header format, whose
    headers carry their own checksums; ``integrity = "fletcher32"``
    records it. A byte flipped in the data or the attributes makes
    :func:`read_database` fail.
    The checksums' cost on reading is measured in
    ``experiments/results/integrity_cost/integrity_cost.md``.

    A failed write (a full disk, a file-size limit) raises ``OSError`` and
    leaves the previous file at ``path`` and the process intact: no HDF5
    object of the failed file outlives the call (:func:`flash_jax.atomic.atomic_hdf5`).

    Raises:
      ValueError: a metadata value that would not read back exactly (see
        :func:`check_metadata`), an empty path or a folder.
      FileNotFoundError: the destination folder does not exist.
      OSError: the file could not be written (``errno`` as the system gave it).
    """
    check_metadata(db.metadata)
    with atomic_hdf5(path, libver=("v108", "latest")) as f:
        _set_attr(f, "format", DATABASE_FORMAT)
        f.attrs["format_version"] = DATABASE_FORMAT_VERSION
        c = db.config
        f.attrs["sensor_width"], f.attrs["sensor_height"] = c.sensor_size
        f.attrs["frame_width"], f.attrs["frame_height"] = c.frame_size
        f.attrs["window_us_numerator"] = c.window_us.numerator
        f.attrs["window_us_denominator"] = c.window_us.denominator
        f.attrs["n_frames"] = len(db)
        _set_attr(f, "integrity", _INTEGRITY)
        for key, value in db.metadata.items():
            _set_attr(f, f"meta_{key}", _attr_value(value))
        rows = _chunk_rows(db)
        arrays = [("packed", db.packed), ("popcounts", db.popcounts)]
        arrays += [("times_us", db.times_us)]
        if db.positions is not None:
            arrays.append(("positions", db.positions))
        for name, data in arrays:
            f.create_dataset(
                name,
                data=data,
                chunks=(rows, *data.shape[1:]),
                maxshape=(None, *data.shape[1:]),
                fletcher32=True,
            )
        if db.positions is not None:
            _set_attr(f["positions"], "kind", db.position_kind)
        _set_attr(f, _ATTRS_DIGEST, _attrs_digest(f))
    return Path(path)


def _set_attr(owner, name: str, value) -> None:
    """``owner.attrs[name] = value``, a ``str`` as fixed-length UTF-8 stored in the attribute.

    h5py stores a ``str`` as a variable-length string, whose bytes live in
    the file's global heap, which has no checksum (a damaged heap can make
    HDF5 loop while reading it); a fixed-length string lives in the
    attribute message, inside the checksummed object header. NUL
    characters are refused before (:func:`check_metadata`); they are the
    padding of fixed-length strings.
    """
    import h5py

    if isinstance(value, str):
        data = value.encode("utf-8")
        owner.attrs.create(
            name, np.bytes_(data), dtype=h5py.string_dtype("utf-8", max(1, len(data)))
        )
    else:
        owner.attrs[name] = value


def _text(value):
    """An attribute value as read, with a string (stored inline: bytes) as ``str``."""
    if isinstance(value, bytes):
        try:
            return value.decode("utf-8")
        except UnicodeDecodeError:
            return value
    return value


def _chunk_rows(db) -> int:
    """Rows per HDF5 chunk: ~1 MB of packed rows (at least one row)."""
    return max(1, min(len(db), (1 << 20) // (4 * db.config.n_words)))


def read_database(path, *, refs: slice | None = None) -> dict:
    """The fields of the database file at ``path``: keyword arguments of ``ReferenceDatabase``.

    ``refs``: None for every reference, or ``slice(a, b)`` (``0 <= a <= b <=
    n_frames``, step 1; None ends mean 0 and ``n_frames``) for rows ``[a,
    b)`` only (a partial load, see :func:`check_row_range`): only those rows
    of ``packed``, ``popcounts``, ``times_us`` and ``positions`` are read
    (HDF5 hyperslabs; the chunks they touch are read and their Fletcher-32
    checksums verified), the memory check counts those rows, and the result
    has ``ref_offset = a`` (0 for a whole load), so row ``j`` is reference
    ``a + j`` of the file.

    Everything is checked before it is used: attribute types and ranges,
    dataset kinds, dtypes and shapes against ``n_frames``, the memory the
    arrays need (refused above the per-call limit of
    :mod:`flash_jax.limits`, before reading), the checksums (files written
    with ``integrity = "fletcher32"``), and the stored popcounts against
    the frames. Files written before checksums existed (no ``integrity``
    attribute) still load; for them only the popcount check detects
    damage to ``packed``, and damage to ``times_us``/``positions`` goes
    unnoticed: save them again to add checksums.

    Raises:
      FileNotFoundError: no such file.
      ValueError: not a flash_jax database, another format version,
        truncated or corrupt (a checksum fails, an attribute or dataset
        is missing or malformed, shapes disagree with the attributes, or
        the stored popcounts do not match the frames); the message names
        the file and the field.
      MemoryLimitError: the declared frames (or the rows of ``refs``) need
        more memory than the limit.
      TypeError: ``refs`` is not a slice.

    Whatever h5py raises on a damaged file (``OSError``, ``KeyError``,
    ``RuntimeError``, ``TypeError`` from inside its object model) becomes the
    ValueError, as does an attribute whose name is not text. A damaged
    *global heap* -- where HDF5 keeps variable-length strings, the way files
    saved before string attributes were stored inline (and files of other
    writers) hold them; it has no checksum -- can make HDF5 itself loop
    while it reads the string; files saved now keep every string inside the
    checksummed object headers, and the damaged-file fuzz
    (``experiments/database_fuzz.py``) finds no hang on them.
    """
    if refs is not None and not isinstance(refs, slice):
        raise TypeError(f"refs must be None or a slice(start, stop), got {type(refs).__name__}")
    if refs is not None:  # the ends' types before the file is opened (h5py's TypeErrors
        try:  # inside mean damage); the range is checked against the file's count below
            check_row_range(refs, _MAX_ROWS)
        except ValueError:
            pass
    path = _database_file(path)
    with _reading(path) as f:
        # the attributes, then their checks, then the datasets' layout, then the data
        attrs = _attributes(path, f)
        config, n, integrity, metadata = _check_attributes(path, attrs)
        dsets, kind = _open_datasets(path, f, n, config)
        if integrity is not None:
            _check_integrity(path, f, attrs, dsets)
        lo, hi = (0, n) if refs is None else check_row_range(refs, n, what=str(path))
        arrays = _read_datasets(path, dsets, lo, hi)
    return {
        "packed": arrays["packed"],
        "popcounts": arrays["popcounts"],
        "times_us": arrays["times_us"],
        "config": config,
        "positions": arrays.get("positions"),
        "position_kind": kind,
        "metadata": metadata,
        "ref_offset": lo,
    }


# --------------------------------------------------------------------------- partial reads


def check_row_range(refs: slice, n: int, *, what: str = "the database") -> tuple[int, int]:
    """``(a, b)`` of ``refs = slice(a, b)`` checked against ``n`` references.

    ``a``/``b`` None mean 0/``n``; plain ints with ``0 <= a <= b <= n`` and
    step None or 1 (no negative or clipped ends: a partial load names the
    rows it wants exactly).

    Raises:
      TypeError: non-integer ends or step.
      ValueError: a step other than 1, ends out of order or outside ``[0, n]``.
    """
    ends = []
    for name, value, default in (("start", refs.start, 0), ("stop", refs.stop, n)):
        if value is None:
            value = default
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise TypeError(f"refs.{name} must be an int or None, got {value!r}")
        ends.append(int(value))
    if refs.step is not None and (
        isinstance(refs.step, bool) or not isinstance(refs.step, int | np.integer) or refs.step != 1
    ):
        raise ValueError(f"refs must be contiguous rows (step 1), got step {refs.step!r}")
    a, b = ends
    if not 0 <= a <= b <= n:
        raise ValueError(
            f"refs = slice({a}, {b}) is not a range of rows of {what}, which holds {n:,} "
            f"references (need 0 <= start <= stop <= {n:,})"
        )
    return a, b


def _database_file(path) -> Path:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no reference database at {path}")
    if path.is_dir():
        raise ValueError(f"{path} is a folder, not a reference database file")
    return path


_MAX_ROWS = 2**63 - 1  # any row count: the range check against the file's count comes later


def database_size(path) -> int:
    """References in the database file at ``path`` (its ``n_frames``), read from the header.

    For splitting a file into partial loads before reading any rows; the
    file's other fields are checked when rows are read (:func:`read_database`).

    Raises:
      FileNotFoundError: no such file.
      ValueError: not a readable flash_jax database file.
    """
    path = _database_file(path)
    with _reading(path) as f:
        attrs = _attributes(path, f)
        fmt = attrs.get("format")
        if not (isinstance(fmt, str) and fmt == DATABASE_FORMAT):
            raise ValueError(f"{path} is not a flash_jax reference database (format={fmt!r})")
        return _int_attr(path, attrs, "n_frames", minimum=0)


#: What h5py raises from inside its object model on a damaged file (besides OSError).
_DAMAGE = (OSError, KeyError, RuntimeError, TypeError, IndexError, OverflowError, AttributeError)


@contextlib.contextmanager
def _reading(path: Path):
    """The file open for reading; h5py's exceptions on damage become a ValueError naming it."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except _DAMAGE as err:
        raise ValueError(
            f"{path} is not a readable HDF5 file (truncated or corrupt?): {err}"
        ) from None
    try:
        with f:
            yield f
    except _DAMAGE as err:
        raise ValueError(
            f"{path} is truncated or corrupt (checksum or read failure: "
            f"{type(err).__name__}: {err})"
        ) from None


def _attributes(path, owner) -> dict:
    """Every attribute of ``owner`` (name -> value, strings as ``str``); names must be text."""
    values = {}
    for name in owner.attrs.keys():
        if not isinstance(name, str):
            raise ValueError(f"{path}: attribute name {name!r} is not text (corrupt file)")
        values[name] = _text(owner.attrs[name])
    return values


def _check_attributes(path, a: dict):
    """``(config, n_frames, integrity, metadata)`` from the root attributes, each checked."""
    fmt = a.get("format")
    if not (isinstance(fmt, str) and fmt == DATABASE_FORMAT):
        raise ValueError(f"{path} is not a flash_jax reference database (format={fmt!r})")
    version = _int_attr(path, a, "format_version")
    if version != DATABASE_FORMAT_VERSION:
        raise ValueError(
            f"{path} has database format version {version}; this flash_jax reads "
            f"version {DATABASE_FORMAT_VERSION}"
        )
    ints = {k: _int_attr(path, a, k, minimum=1) for k in _CONFIG_ATTRS}
    try:
        config = FrameConfig(
            sensor_size=(ints["sensor_width"], ints["sensor_height"]),
            frame_size=(ints["frame_width"], ints["frame_height"]),
            window_us=Fraction(ints["window_us_numerator"], ints["window_us_denominator"]),
        )
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: bad frame configuration: {err}") from None
    n = _int_attr(path, a, "n_frames", minimum=0)
    integrity = a.get("integrity")
    if integrity is not None and not (isinstance(integrity, str) and integrity == _INTEGRITY):
        raise ValueError(f"{path}: unknown integrity scheme {integrity!r}")
    metadata = {k[5:]: _read_meta(path, k, v) for k, v in a.items() if k.startswith("meta_")}
    return config, n, integrity, metadata


_CONFIG_ATTRS = (
    "sensor_width",
    "sensor_height",
    "frame_width",
    "frame_height",
    "window_us_numerator",
    "window_us_denominator",
)


def _open_datasets(path, f, n: int, config):
    """The datasets (kinds, dtypes, shapes checked) and the positions' ``kind`` (or None)."""
    dsets = {
        "packed": _dataset(path, f, "packed", (n, config.n_words), np.uint32),
        "popcounts": _dataset(path, f, "popcounts", (n,), np.integer),
        "times_us": _dataset(path, f, "times_us", (n,), np.floating),
    }
    kind = None
    if "positions" in f:
        dsets["positions"] = _dataset(path, f, "positions", (n, None), np.floating)
        kind = _attributes(path, dsets["positions"]).get("kind")
        if not isinstance(kind, str):
            raise ValueError(f"{path}: positions attribute 'kind' = {kind!r}")
    return dsets, kind


def _check_integrity(path, f, attrs: dict, dsets: dict) -> None:
    """Every dataset carries its checksum filter; the attributes match their digest."""
    unchecked = [k for k, ds in dsets.items() if not ds.fletcher32]
    if unchecked:
        raise ValueError(f"{path}: datasets {unchecked} lack their checksums")
    if attrs.get(_ATTRS_DIGEST) != _attrs_digest(f):
        raise ValueError(
            f"{path}: the attributes fail their checksum ({_ATTRS_DIGEST}; corrupt or edited file)"
        )


def _read_datasets(path, dsets: dict, lo: int, hi: int) -> dict:
    """Rows ``[lo, hi)`` of every dataset, after their memory is checked against the limit.

    A partial read is a hyperslab: only the chunks holding those rows are
    read, and so checksum-verified.
    """
    per_frame = sum(ds.dtype.itemsize * int(np.prod(ds.shape[1:])) for ds in dsets.values())
    check_allocation(
        f"{path}",
        hi - lo,
        per_frame,
        unit="frames",
        advice="the file declares too many frames for this machine (a crafted or corrupt file?)",
    )
    arrays = {}
    for name, ds in dsets.items():
        try:
            arrays[name] = ds[lo:hi]
        except _DAMAGE as err:
            raise ValueError(
                f"{path}: dataset {name!r} fails its checksum or cannot be read "
                f"(corrupt file): {err}"
            ) from None
    return arrays


_INTEGRITY = "fletcher32"
_ATTRS_DIGEST = "attributes_sha256"


def _attrs_digest(f) -> str:
    """SHA-256 over the file's attributes (but this digest) and those of its datasets."""
    import hashlib

    h = hashlib.sha256()
    for owner in (f, *(f[k] for k in sorted(f.keys()))):
        for name in sorted(owner.attrs.keys()):
            if owner is f and name == _ATTRS_DIGEST:
                continue
            value = _text(owner.attrs[name])  # inline (bytes) or heap (str) strings alike
            value = value.tolist() if hasattr(value, "tolist") else value
            h.update(f"{owner.name}\0{name}\0{type(value).__name__}\0{value!r}\0".encode())
    return h.hexdigest()


_INT64 = np.iinfo(np.int64)


def check_metadata(metadata: dict) -> None:
    """Raise unless every ``metadata`` item round-trips exactly through a saved file.

    Keys are non-empty strings without NUL characters; values are ``str``
    (no NUL, encodable as UTF-8), ``bool``, ``int`` within int64 or ``float``
    (numpy scalars of those kinds too; they load as the Python type).
    Lists, dicts, None, arrays and bytes are refused: store them as a string
    (e.g. JSON) instead.

    Raises:
      TypeError: a key or value of another type (the key is named).
      ValueError: an int outside int64, a string that HDF5 cannot keep.
    """
    for key, value in metadata.items():
        if not isinstance(key, str) or not key or "\0" in key:
            raise TypeError(f"metadata keys must be non-empty strings, got {key!r}")
        _attr_value(value, key=key)


def _attr_value(value, *, key=None):
    """``value`` as the HDF5 attribute that reads back equal to it, or raise naming ``key``."""
    if isinstance(value, bool | np.bool_):
        return np.bool_(value)
    if isinstance(value, int | np.integer):
        if not _INT64.min <= int(value) <= _INT64.max:
            raise ValueError(f"metadata[{key!r}] = {value} does not fit int64")
        return np.int64(value)
    if isinstance(value, float | np.floating):
        return np.float64(value)
    if isinstance(value, str):
        if "\0" in value:
            raise ValueError(f"metadata[{key!r}] holds a NUL character, which HDF5 drops")
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise ValueError(f"metadata[{key!r}] = {value!r} is not valid UTF-8") from None
        return value
    raise TypeError(
        f"metadata[{key!r}] = {value!r} ({type(value).__name__}) cannot be saved exactly; "
        "use str, bool, int or float (e.g. json.dumps a list or dict)"
    )


def _read_meta(path, name, value):
    if isinstance(value, str):
        return value
    if isinstance(value, np.bool_ | np.integer | np.floating):
        return value.item()
    raise ValueError(
        f"{path}: metadata attribute {name!r} is {type(value).__name__} "
        f"{getattr(value, 'shape', '')}, expected a str or number scalar"
    )


def _int_attr(path, attrs, name, *, minimum=None) -> int:
    if name not in attrs:
        raise ValueError(f"{path} lacks the attribute {name!r} (truncated or corrupt)")
    value = attrs[name]
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ValueError(f"{path}: attribute {name!r} = {value!r} is not an integer")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{path}: attribute {name!r} = {value} must be >= {minimum}")
    return value


def _dataset(path, f, name, shape, kind):
    import h5py

    if name not in f:
        raise ValueError(f"{path} lacks the dataset {name!r} (truncated?)")
    ds = f.get(name, getlink=False)
    if not isinstance(ds, h5py.Dataset):
        raise ValueError(f"{path}: {name!r} is a {type(ds).__name__}, expected a dataset")
    if not np.issubdtype(ds.dtype, kind):
        raise ValueError(f"{path}: dataset {name!r} has dtype {ds.dtype}, expected {kind.__name__}")
    if len(ds.shape) != len(shape) or any(
        want is not None and got != want for got, want in zip(ds.shape, shape, strict=True)
    ):
        want = ", ".join("d" if w is None else str(w) for w in shape)
        want = f"({want},)" if len(shape) == 1 else f"({want})"
        raise ValueError(
            f"{path}: dataset {name!r} is {ds.shape}, expected {want} (truncated or corrupt)"
        )
    return ds
