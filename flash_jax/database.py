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
``format_version = 1``), written atomically; the file format is
:mod:`flash_jax.database_file`.

Searching goes through an index (:meth:`ReferenceDatabase.index`:
``"dense"``, ``"transposed"`` or ``"auto"`` = both, see
:mod:`flash_jax.search`). Lifecycle of the indexes: each layout is built on
first use and kept *for this database object* (a cache keyed on its
identity, outside its fields, released with it), so repeated queries reuse
it; a database made by :func:`dataclasses.replace` or :meth:`subsample` is
another object and builds its own, so it never serves an index of other
frames.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .bits import popcount
from .checks import check_positive
from .database_file import (
    DATABASE_FORMAT,
    DATABASE_FORMAT_VERSION,
    check_metadata,
    read_database,
    write_database,
)
from .frames import DEFAULT_FRAME_SIZE, FrameConfig, packed_frames
from .limits import MAX_REFERENCES
from .search import LAYOUTS, DenseIndex, HybridIndex, TransposedIndex
from .traverse import POSITION_KINDS, Positions, Traverse

__all__ = ["DATABASE_FORMAT", "DATABASE_FORMAT_VERSION", "ReferenceDatabase", "check_metadata"]


#: The indexes each database object has built: {database: {layout: index}}. Keyed on
#: the object itself (hashed by identity, ``eq=False``), so ``replace`` starts empty.
_INDEXES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_INDEX_LOCK = threading.Lock()


@dataclass(frozen=True, eq=False)
class ReferenceDatabase:
    """Packed reference frames with their times, positions and frame config.

    Build one with :meth:`from_events` or :meth:`from_traverse`; search it
    through :meth:`index` (``db.index().search(packed_queries)``, the
    contract of :mod:`flash_jax.search.index`) or :meth:`match_events` (raw
    events).

    Attributes:
      packed: uint32 ``(n, n_words)``.
      popcounts: int32 ``(n,)``.
      times_us: float64 ``(n,)`` window starts in µs.
      config: the frame configuration.
      positions: float64 ``(n, d)`` or None.
      position_kind: one of ``metres, latlon, percent, frame`` or None.
      metadata: free-form str/number facts (source, traverse name, ...).
      ref_offset: global index of row 0: 0, or ``a`` for the rows ``[a, b)``
        of a file read by ``load(path, refs=slice(a, b))``, whose row ``j``
        is reference ``ref_offset + j`` of the file (the indices a search of
        this part returns are local: add ``ref_offset``). Not saved: a
        saved part is a database of its own rows.
    """

    packed: np.ndarray
    popcounts: np.ndarray
    times_us: np.ndarray
    config: FrameConfig
    positions: np.ndarray | None = None
    position_kind: str | None = None
    metadata: dict = field(default_factory=dict)
    ref_offset: int = 0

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
        offset = self.ref_offset
        if isinstance(offset, bool) or not isinstance(offset, int | np.integer) or offset < 0:
            raise ValueError(f"ref_offset must be an int >= 0, got {offset!r}")
        object.__setattr__(self, "ref_offset", int(offset))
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
        step = check_positive("step", step)
        meta = dict(self.metadata)
        meta["subsample_step"] = int(meta.get("subsample_step", 1)) * int(step)
        return replace(
            self,
            packed=self.packed[::step].copy(),
            popcounts=self.popcounts[::step].copy(),
            times_us=self.times_us[::step].copy(),
            positions=None if self.positions is None else self.positions[::step].copy(),
            metadata=meta,
        )

    # ------------------------------------------------------------------ querying

    def index(self, *, layout: str = "auto"):
        """The search index of this database, built on first use and kept with it.

        Args:
          layout: ``"dense"`` (:class:`flash_jax.search.DenseIndex`, about the
            packed size in memory), ``"transposed"``
            (:class:`flash_jax.search.TransposedIndex`, about the packed size)
            or ``"auto"`` (:class:`flash_jax.search.HybridIndex`: both, the
            faster per query batch). Each layout is built once per database
            object (``"auto"`` reuses a dense or transposed index built
            before) and released with the object (module docstring).

        Returns:
          The index (:class:`flash_jax.search.Index`): ``index.search(queries,
          k=None, rac=True)`` gives ``(indices, scores)`` (JAX arrays),
          identical for every layout. The index knows the frame size, so
          queries with padding bits set are rejected; check a stated frame
          size with :meth:`check_compatible`.

        Raises:
          ValueError: an unknown ``layout``.
        """
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        with _INDEX_LOCK:  # one build per layout, also when threads ask at once
            built = _INDEXES.setdefault(self, {})
            size = self.config.frame_size
            if layout in ("dense", "auto") and "dense" not in built:
                built["dense"] = DenseIndex.build(self.packed, frame_size=size)
            if layout in ("transposed", "auto") and "transposed" not in built:
                built["transposed"] = TransposedIndex.build(self.packed, frame_size=size)
            if layout == "auto" and "auto" not in built:
                built["auto"] = HybridIndex(dense=built["dense"], transposed=built["transposed"])
            return built[layout]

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
        k: int | None = None,
        layout: str = "dense",
        **frame_options,
    ):
        """Cut ``events`` into query windows with this database's config and match them.

        ``layout`` as for :meth:`index`; ``frame_options`` as for
        :meth:`query_frames`.

        Returns:
          ``(indices, scores, starts_us)``: numpy int32 and float32
          ``(n_query,)`` (``(n_query, k)`` with ``k``) and the window starts.
        """
        packed, starts = self.query_frames(events, **frame_options)
        idx, score = self.index(layout=layout).search(packed, k=k, rac=rac)
        return np.asarray(idx), np.asarray(score), starts

    # ------------------------------------------------------------------ files

    def save(self, path) -> Path:
        """Write the database to HDF5 at ``path``, atomically (temp file + rename).

        The file format, its integrity checks and the errors:
        :func:`flash_jax.database_file.write_database`.
        """
        return write_database(self, path)

    @classmethod
    def load(cls, path, *, refs: slice | None = None) -> ReferenceDatabase:
        """Read a database written by :meth:`save`, every field checked before use.

        ``refs=slice(a, b)`` reads only references ``[a, b)`` (a partial load,
        e.g. one process's share of a map split over processes; the file's
        size: :func:`flash_jax.database_file.database_size`): the result
        holds those rows, with ``ref_offset = a``.

        The checks and the errors: :func:`flash_jax.database_file.read_database`;
        fields that read but do not form a valid database raise ValueError
        naming the file.
        """
        fields = read_database(path, refs=refs)
        try:
            return cls(**fields)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path} is corrupt: {err}") from None
