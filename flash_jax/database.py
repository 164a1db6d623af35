"""The reference database: packed frames + everything needed to query them.

A :class:`ReferenceDatabase` holds, for ``n`` reference windows:

* ``packed`` -- uint32 ``(n, n_words)`` binary frames (bit order of
  :mod:`flash_jax.bits`);
* ``popcounts`` -- int32 ``(n,)`` active pixels ``|R|``;
* ``times_us`` -- float64 ``(n,)`` window start times (µs);
* ``positions`` -- optional float64 ``(n, d)`` ground truth at the window
  starts, with its ``position_kind`` (see :mod:`flash_jax.traverse`);
* ``config`` -- the :class:`~flash_jax.frames.FrameConfig` (sensor size, frame
  size, window) every query must share.

It saves to / loads from HDF5 (``format = "flash_jax.reference_database"``,
``format_version = 1``; layout in :meth:`ReferenceDatabase.save`), written
atomically.

Searching goes through an index built from it once
(:meth:`ReferenceDatabase.index`: ``"dense"``, ``"transposed"`` or
``"auto"`` = both, see :mod:`flash_jax.search`); the database keeps the
layouts it has built, so repeated queries reuse them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from fractions import Fraction
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .bits import popcount
from .frames import DEFAULT_FRAME_SIZE, FrameConfig, packed_frames
from .limits import MAX_REFERENCES, check_allocation
from .search import LAYOUTS, DenseIndex, HybridIndex, TransposedIndex
from .traverse import POSITION_KINDS, Positions, Traverse

__all__ = ["DATABASE_FORMAT", "DATABASE_FORMAT_VERSION", "ReferenceDatabase", "check_metadata"]

DATABASE_FORMAT = "flash_jax.reference_database"
DATABASE_FORMAT_VERSION = 1


class _Layouts:
    """The indexes a database has built (mutable slots inside the frozen database)."""

    def __init__(self):
        self.dense: DenseIndex | None = None
        self.transposed: TransposedIndex | None = None
        self.hybrid: HybridIndex | None = None  # both, with its measured cost model


@dataclass(frozen=True, eq=False)
class ReferenceDatabase:
    """Packed reference frames with their times, positions and frame config.

    Build one with :meth:`from_events` or :meth:`from_traverse`; search it
    through :meth:`index` (``db.index().search(packed_queries)``), or with
    :meth:`match` (packed frames, numpy results) / :meth:`match_events` (raw
    events).

    Attributes:
      packed: uint32 ``(n, n_words)``.
      popcounts: int32 ``(n,)``.
      times_us: float64 ``(n,)`` window starts in µs.
      config: the frame configuration.
      positions: float64 ``(n, d)`` or None.
      position_kind: one of ``metres, latlon, percent, frame`` or None.
      metadata: free-form str/number facts (source, traverse name, ...).
    """

    packed: np.ndarray
    popcounts: np.ndarray
    times_us: np.ndarray
    config: FrameConfig
    positions: np.ndarray | None = None
    position_kind: str | None = None
    metadata: dict = field(default_factory=dict)
    _layouts: _Layouts = field(default_factory=lambda: _Layouts(), repr=False, compare=False)

    def __post_init__(self):
        packed = np.asarray(self.packed)
        if packed.dtype != np.uint32 or packed.ndim != 2:
            raise TypeError(
                f"packed must be uint32 (n, n_words), got {packed.dtype} {packed.shape}"
            )
        if not isinstance(self.config, FrameConfig):
            raise TypeError(f"config must be a FrameConfig, got {type(self.config).__name__}")
        if packed.shape[1] != self.config.n_words:
            raise ValueError(
                f"packed frames have {packed.shape[1]} words but {self.config.frame_size[0]}x"
                f"{self.config.frame_size[1]} frames need {self.config.n_words}"
            )
        n = packed.shape[0]
        if n > MAX_REFERENCES:
            raise ValueError(f"{n:,} references exceed the limit of {MAX_REFERENCES:,} (int32)")
        pops = np.asarray(self.popcounts)
        if pops.dtype == bool or not (np.issubdtype(pops.dtype, np.integer) or pops.size == 0):
            raise TypeError(f"popcounts must be integers (int32), got dtype {pops.dtype}")
        pops = pops.astype(np.int32)
        times = np.asarray(self.times_us)
        if times.dtype == bool or not np.issubdtype(times.dtype, np.number):
            raise TypeError(f"times_us must be numbers (float64 us), got dtype {times.dtype}")
        times = times.astype(np.float64)
        if pops.shape != (n,) or times.shape != (n,):
            raise ValueError(
                f"popcounts {pops.shape} and times_us {times.shape} must both be ({n},)"
            )
        if not np.all(np.isfinite(times)):
            bad = int(np.flatnonzero(~np.isfinite(times))[0])
            raise ValueError(f"times_us[{bad}] = {times[bad]} is not finite")
        pad = self.config.n_words * 32 - self.config.n_pixels
        if pad and n and np.any(packed[:, -1] >> np.uint32(32 - pad)):
            bad = int(np.flatnonzero(packed[:, -1] >> np.uint32(32 - pad))[0])
            raise ValueError(
                f"reference {bad} has padding bits set (bits past the "
                f"{self.config.n_pixels} pixels of a {self.config.frame_size[0]}x"
                f"{self.config.frame_size[1]} frame must be zero)"
            )
        actual = popcount(packed)
        if not np.array_equal(actual, pops):
            bad = int(np.flatnonzero(actual != pops)[0])
            raise ValueError(
                f"popcounts[{bad}] = {pops[bad]} but reference {bad} has {actual[bad]} active "
                "pixels (pass popcounts=flash_jax.popcount(packed))"
            )
        if self.positions is not None:
            pos = np.asarray(self.positions)
            if pos.dtype == bool or not np.issubdtype(pos.dtype, np.number):
                raise TypeError(f"positions must be numbers, got dtype {pos.dtype}")
            pos = pos.astype(np.float64)
            if pos.ndim == 1:
                pos = pos[:, None]
            if pos.ndim != 2 or pos.shape[0] != n:
                raise ValueError(f"positions must be ({n}, d), got {pos.shape}")
            if self.position_kind not in POSITION_KINDS:
                raise ValueError(
                    f"position_kind must be one of {POSITION_KINDS}, got {self.position_kind!r}"
                )
            object.__setattr__(self, "positions", pos)
        elif self.position_kind is not None:
            raise ValueError("position_kind given without positions")
        if not isinstance(self.metadata, dict):
            raise TypeError(f"metadata must be a dict, got {type(self.metadata).__name__}")
        check_metadata(self.metadata)
        object.__setattr__(self, "packed", packed)
        object.__setattr__(self, "popcounts", pops)
        object.__setattr__(self, "times_us", times)

    # ------------------------------------------------------------------ building

    @classmethod
    def from_events(
        cls,
        events,
        window_us,
        *,
        sensor_size=(346, 260),
        frame_size=DEFAULT_FRAME_SIZE,
        t_start=None,
        t_end=None,
        positions: Positions | None = None,
        metadata: dict | None = None,
    ) -> ReferenceDatabase:
        """Cut an event stream into windows and pack one reference per window.

        Args:
          events: event stream (:data:`flash_jax.EVENT_DTYPE`).
          window_us: window duration (µs, or a string such as ``"0.125ms"``).
          sensor_size, frame_size, t_start, t_end: as :func:`flash_jax.binary_frames`.
          positions: optional ground truth; sampled at each window **start**.
          metadata: extra facts to store with the database.
        """
        config = FrameConfig(sensor_size=sensor_size, frame_size=frame_size, window_us=window_us)
        packed, starts = packed_frames(
            events,
            config.window_us,
            sensor_size=config.sensor_size,
            frame_size=config.frame_size,
            t_start=t_start,
            t_end=t_end,
        )
        return cls.from_frames(
            packed, starts, config=config, positions=positions, metadata=metadata
        )

    @classmethod
    def from_frames(
        cls,
        packed,
        times_us,
        *,
        config: FrameConfig,
        positions: Positions | None = None,
        metadata: dict | None = None,
    ) -> ReferenceDatabase:
        """A database of frames already packed with ``config`` (:func:`flash_jax.packed_frames`).

        Args:
          packed: uint32 ``(n, n_words)`` frames.
          times_us: ``(n,)`` their window starts (µs).
          config: the :class:`~flash_jax.frames.FrameConfig` they were made with.
          positions: optional ground truth; sampled at each window **start**.
          metadata: extra facts to store with the database.
        """
        return cls(
            packed=packed,
            popcounts=popcount(packed),
            times_us=times_us,
            config=config,
            positions=positions.at(times_us) if positions is not None else None,
            position_kind=positions.kind if positions is not None else None,
            metadata=dict(metadata or {}),
        )

    @classmethod
    def from_traverse(
        cls,
        traverse: Traverse,
        window_us,
        *,
        frame_size=DEFAULT_FRAME_SIZE,
        t_start=None,
        t_end=None,
    ) -> ReferenceDatabase:
        """:meth:`from_events` on a :class:`~flash_jax.traverse.Traverse` (positions included)."""
        return cls.from_events(
            traverse.events,
            window_us,
            sensor_size=traverse.sensor_size,
            frame_size=frame_size,
            t_start=t_start,
            t_end=t_end,
            positions=traverse.positions,
            metadata={"traverse": traverse.name},
        )

    def __len__(self) -> int:
        return int(self.packed.shape[0])

    def subsample(self, step: int) -> ReferenceDatabase:
        """Every ``step``-th reference (``refs[::step]``), as in the paper's halving study.

        Indices of the result are into the subsampled database; the original
        index of result ``j`` is ``j * step``.
        """
        if isinstance(step, bool) or not isinstance(step, int | np.integer) or step < 1:
            raise ValueError(f"step must be a positive integer, got {step!r}")
        meta = dict(self.metadata)
        meta["subsample_step"] = int(meta.get("subsample_step", 1)) * int(step)
        return replace(
            self,
            packed=self.packed[::step].copy(),
            popcounts=self.popcounts[::step].copy(),
            times_us=self.times_us[::step].copy(),
            positions=None if self.positions is None else self.positions[::step].copy(),
            metadata=meta,
            _layouts=_Layouts(),
        )

    # ------------------------------------------------------------------ querying

    def index(self, *, layout: str = "auto"):
        """The search index of this database, built on first use and kept.

        Args:
          layout: ``"dense"`` (:class:`flash_jax.search.DenseIndex`, about the
            packed size in memory), ``"transposed"``
            (:class:`flash_jax.search.TransposedIndex`, about the packed size;
            ~10 s per 10^6 references of 86x65 frames to build on 2 CPU cores)
            or ``"auto"`` (:class:`flash_jax.search.HybridIndex`: both, the
            faster per query batch). Each layout is built once per database
            and shared (``"auto"`` reuses a dense or transposed index built
            before).

        Returns:
          The index; ``index.search(queries, k=None, rac=True)`` gives
          ``(indices, scores)`` (JAX arrays), identical for every layout. The
          index knows the frame size, so queries with padding bits set (or
          of another stated ``frame_size``) are rejected.
        """
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        slots = self._layouts
        size = self.config.frame_size
        if layout in ("dense", "auto") and slots.dense is None:
            slots.dense = DenseIndex.build(self.packed, frame_size=size)
        if layout in ("transposed", "auto") and slots.transposed is None:
            slots.transposed = TransposedIndex.build(self.packed, frame_size=size)
        if layout == "dense":
            return slots.dense
        if layout == "transposed":
            return slots.transposed
        if slots.hybrid is None:
            slots.hybrid = HybridIndex(dense=slots.dense, transposed=slots.transposed)
        return slots.hybrid

    def prepared(self, *, ref_chunk: int | None = None) -> DenseIndex:
        """The dense index (:meth:`index` with ``layout="dense"``).

        Args:
          ref_chunk: references per scan step; None = the kernel's default
            (the kept index); another value builds a new index, not kept.
        """
        if ref_chunk is None:
            return self.index(layout="dense")
        return DenseIndex.build(self.packed, frame_size=self.config.frame_size, ref_chunk=ref_chunk)

    def transposed(self) -> TransposedIndex:
        """The transposed index (:meth:`index` with ``layout="transposed"``)."""
        return self.index(layout="transposed")

    def check_compatible(self, config: FrameConfig, *, check_window: bool = False) -> None:
        """Raise ValueError if frames made with ``config`` cannot query this database."""
        mine = self.config
        if config.frame_size != mine.frame_size:
            raise ValueError(
                f"query frames are {config.frame_size[0]}x{config.frame_size[1]} but the database "
                f"was built for {mine.frame_size[0]}x{mine.frame_size[1]}"
            )
        if config.sensor_size != mine.sensor_size:
            raise ValueError(
                f"query events come from a {config.sensor_size[0]}x{config.sensor_size[1]} sensor "
                f"but the database was built from {mine.sensor_size[0]}x{mine.sensor_size[1]}"
            )
        if check_window and config.window_us != mine.window_us:
            raise ValueError(
                f"query windows are {config.window_us} us but the database uses "
                f"{mine.window_us} us (pass check_window=False to allow it)"
            )

    def match(
        self,
        queries,
        *,
        frame_size=None,
        rac: bool = True,
        top_k: int | None = None,
        query_batch: int = 256,
        ref_chunk: int | None = None,
        layout: str = "dense",
    ):
        """Best reference(s) of packed query frames, as numpy arrays.

        ``self.index(layout).search(queries, k=top_k, rac=rac,
        frame_size=frame_size)`` with numpy results (kept for existing
        callers; the index is built once and reused).

        Args:
          queries: uint32 ``(n_query, n_words)`` packed frames.
          frame_size: the queries' ``(width, height)``, checked against the
            database when given (recommended; the word count and the padding
            bits are always checked).
          query_batch: queries per dense kernel call (per layout decision
            for ``"auto"``, at most 64).
          ref_chunk: the dense kernel's scan chunk (None = default).
          layout: ``"dense"`` (default), ``"transposed"`` or ``"auto"``
            (see :meth:`index`). All give the same answer.

        Returns:
          ``(indices, scores)`` as numpy arrays (int32, float32).
        """
        if frame_size is not None:
            self.check_compatible(
                FrameConfig(
                    sensor_size=self.config.sensor_size,
                    frame_size=frame_size,
                    window_us=self.config.window_us,
                )
            )
        q = np.asarray(queries)
        if q.ndim == 2 and q.shape[1] != self.config.n_words:
            raise ValueError(
                f"query frames have {q.shape[1]} words per frame but the database's "
                f"{self.config.frame_size[0]}x{self.config.frame_size[1]} frames have "
                f"{self.config.n_words}: they were built with another frame size"
            )
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        if layout == "dense":
            index = self.prepared(ref_chunk=ref_chunk)
            idx, score = index.search(q, k=top_k, rac=rac, query_batch=query_batch)
        elif layout == "transposed":
            idx, score = self.index(layout="transposed").search(q, k=top_k, rac=rac)
        else:
            batch = min(query_batch, 64)
            idx, score = self.index(layout="auto").search(q, k=top_k, rac=rac, query_batch=batch)
        return np.asarray(idx), np.asarray(score)

    def query_frames(self, events, *, window_us=None, sensor_size=None, t_start=None, t_end=None):
        """Packed query frames from ``events`` made with this database's config.

        Returns:
          ``(packed, starts_us)`` as :func:`flash_jax.packed_frames`.
        """
        config = FrameConfig(
            sensor_size=self.config.sensor_size if sensor_size is None else sensor_size,
            frame_size=self.config.frame_size,
            window_us=self.config.window_us if window_us is None else window_us,
        )
        self.check_compatible(config)
        return packed_frames(
            events,
            config.window_us,
            sensor_size=config.sensor_size,
            frame_size=config.frame_size,
            t_start=t_start,
            t_end=t_end,
        )

    def match_events(
        self,
        events,
        *,
        rac: bool = True,
        top_k: int | None = None,
        layout: str = "dense",
        **frame_options,
    ):
        """Cut ``events`` into query windows with this database's config and match them.

        ``layout`` as for :meth:`match`.

        Returns:
          ``(indices, scores, starts_us)``.
        """
        packed, starts = self.query_frames(events, **frame_options)
        idx, score = self.match(packed, rac=rac, top_k=top_k, layout=layout)
        return idx, score, starts

    # ------------------------------------------------------------------ files

    def save(self, path) -> Path:
        """Write the database to HDF5, atomically (temp file + rename).

        Layout::

            /packed     uint32  (n, n_words)
            /popcounts  int32   (n,)
            /times_us   float64 (n,)
            /positions  float64 (n, d)   optional, attr kind
            attrs: format, format_version, sensor_width, sensor_height,
                   frame_width, frame_height, window_us_numerator,
                   window_us_denominator, n_frames, integrity, meta_<key>...

        Integrity: every dataset carries HDF5's Fletcher-32 checksum filter
        (verified on every read of a chunk), the attributes a SHA-256 digest
        (``attributes_sha256``, over every other attribute, string values
        included), and the file uses the HDF5 1.8 object-header format, whose
        headers carry their own checksums; ``integrity = "fletcher32"``
        records it. A byte flipped in the data or the attributes makes
        :meth:`load` fail.
        Cost, measured by ``experiments/integrity_cost.py`` (500,000 86x65
        references, 357 MB, 2-core machine at load ~6): a full :meth:`load`
        takes 1.28x as long as for the same file without checksums (506 vs
        395 ms p50); the checksummed read of ``packed`` alone is 1.84x the
        plain read. The file grows by 0.014 %.

        Raises:
          ValueError: a metadata value that would not read back exactly (see
            :func:`check_metadata`), an empty path or a folder.
          FileNotFoundError: the destination folder does not exist.
        """
        import h5py

        check_metadata(self.metadata)
        with atomic_path(path) as tmp:  # the raw path: Path("") would read as "."
            with h5py.File(tmp, "w", libver=("v108", "latest")) as f:
                f.attrs["format"] = DATABASE_FORMAT
                f.attrs["format_version"] = DATABASE_FORMAT_VERSION
                c = self.config
                f.attrs["sensor_width"], f.attrs["sensor_height"] = c.sensor_size
                f.attrs["frame_width"], f.attrs["frame_height"] = c.frame_size
                f.attrs["window_us_numerator"] = c.window_us.numerator
                f.attrs["window_us_denominator"] = c.window_us.denominator
                f.attrs["n_frames"] = len(self)
                f.attrs["integrity"] = _INTEGRITY
                for key, value in self.metadata.items():
                    f.attrs[f"meta_{key}"] = _attr_value(value)
                rows = self._h5_chunks()[0]
                arrays = [("packed", self.packed), ("popcounts", self.popcounts)]
                arrays += [("times_us", self.times_us)]
                if self.positions is not None:
                    arrays.append(("positions", self.positions))
                for name, data in arrays:
                    f.create_dataset(
                        name,
                        data=data,
                        chunks=(rows, *data.shape[1:]),
                        maxshape=(None, *data.shape[1:]),
                        fletcher32=True,
                    )
                if self.positions is not None:
                    f["positions"].attrs["kind"] = self.position_kind
                f.attrs[_ATTRS_DIGEST] = _attrs_digest(f)
        return Path(path)

    def _h5_chunks(self):
        # ~1 MB chunks of packed rows (at least one row; a chunk may exceed an empty dataset)
        return (max(1, min(len(self), (1 << 20) // (4 * self.config.n_words))), self.config.n_words)

    @classmethod
    def load(cls, path) -> ReferenceDatabase:
        """Read a database written by :meth:`save`.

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
          MemoryLimitError: the declared frames need more memory than the limit.
        """
        import h5py

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no reference database at {path}")
        if path.is_dir():
            raise ValueError(f"{path} is a folder, not a reference database file")
        try:
            f = h5py.File(path, "r")
        except OSError as err:
            raise ValueError(f"{path} is not a readable HDF5 file (truncated or corrupt?): {err}")
        try:
            with f:
                a = f.attrs
                fmt = a.get("format")
                if not (isinstance(fmt, str) and fmt == DATABASE_FORMAT):
                    raise ValueError(
                        f"{path} is not a flash_jax reference database (format={fmt!r})"
                    )
                version = _int_attr(path, a, "format_version")
                if version != DATABASE_FORMAT_VERSION:
                    raise ValueError(
                        f"{path} has database format version {version}; this flash_jax reads "
                        f"version {DATABASE_FORMAT_VERSION}"
                    )
                ints = {
                    k: _int_attr(path, a, k, minimum=1)
                    for k in (
                        "sensor_width",
                        "sensor_height",
                        "frame_width",
                        "frame_height",
                        "window_us_numerator",
                        "window_us_denominator",
                    )
                }
                try:
                    config = FrameConfig(
                        sensor_size=(ints["sensor_width"], ints["sensor_height"]),
                        frame_size=(ints["frame_width"], ints["frame_height"]),
                        window_us=Fraction(
                            ints["window_us_numerator"], ints["window_us_denominator"]
                        ),
                    )
                except (TypeError, ValueError) as err:
                    raise ValueError(f"{path}: bad frame configuration: {err}") from None
                n = _int_attr(path, a, "n_frames", minimum=0)
                integrity = a.get("integrity")
                if integrity is not None and not (
                    isinstance(integrity, str) and integrity == _INTEGRITY
                ):
                    raise ValueError(f"{path}: unknown integrity scheme {integrity!r}")
                dsets = {
                    "packed": _dataset(path, f, "packed", (n, config.n_words), np.uint32),
                    "popcounts": _dataset(path, f, "popcounts", (n,), np.integer),
                    "times_us": _dataset(path, f, "times_us", (n,), np.floating),
                }
                if "positions" in f:
                    ds = _dataset(path, f, "positions", (n, None), np.floating)
                    dsets["positions"] = ds
                    kind = ds.attrs.get("kind")
                    if not isinstance(kind, str):
                        raise ValueError(f"{path}: positions attribute 'kind' = {kind!r}")
                else:
                    kind = None
                metadata = {}
                for k, v in a.items():
                    if k.startswith("meta_"):
                        metadata[k[5:]] = _read_meta(path, k, v)
                if integrity is not None:
                    unchecked = [k for k, ds in dsets.items() if not ds.fletcher32]
                    if unchecked:
                        raise ValueError(f"{path}: datasets {unchecked} lack their checksums")
                    if a.get(_ATTRS_DIGEST) != _attrs_digest(f):
                        raise ValueError(
                            f"{path}: the attributes fail their checksum ({_ATTRS_DIGEST}; "
                            "corrupt or edited file)"
                        )
                per_frame = sum(
                    ds.dtype.itemsize * int(np.prod(ds.shape[1:])) for ds in dsets.values()
                )
                check_allocation(
                    f"{path}",
                    n,
                    per_frame,
                    unit="frames",
                    advice="the file declares too many "
                    "frames for this machine (a crafted or corrupt file?)",
                )
                arrays = {}
                for name, ds in dsets.items():
                    try:
                        arrays[name] = ds[...]
                    except OSError as err:
                        raise ValueError(
                            f"{path}: dataset {name!r} fails its checksum or cannot be read "
                            f"(corrupt file): {err}"
                        ) from None
        except (OSError, KeyError) as err:
            raise ValueError(
                f"{path} is truncated or corrupt (checksum or read failure): {err}"
            ) from None
        try:
            return cls(
                packed=arrays["packed"],
                popcounts=arrays["popcounts"],
                times_us=arrays["times_us"],
                config=config,
                positions=arrays.get("positions"),
                position_kind=kind,
                metadata=metadata,
            )
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path} is corrupt: {err}") from None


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
            value = owner.attrs[name]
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
