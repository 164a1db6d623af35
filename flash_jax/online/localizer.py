"""The streaming localiser: event packets in, one place estimate per window out.

:class:`Localizer` cuts a stream that arrives in packets into the same
windows as the offline path (:func:`flash_jax.packed_frames` on the whole
stream) and searches every closed window against a reference database.

Window rules (exactly the offline ones, :mod:`flash_jax.windows`):

* windows are half-open ``[t0 + i*delta, t0 + (i+1)*delta)`` with an exact
  Fraction ``delta`` (µs); ``t0`` is ``t_start`` or the first event; events
  before ``t0`` are ignored, as offline;
* windows are cut on **event timestamps**, never on the wall clock: window
  ``i`` closes when an event at or after its end arrives (a later packet may
  still hold events with the timestamp of the last one seen, so a window
  whose last microsecond holds the newest event stays open);
* empty windows are kept: they get a flagged estimate (``empty=True``,
  ``index=-1``, ``score=0``) without a search;
* :meth:`Localizer.flush` ends the stream like the offline default
  ``t_end = last event + 1``: it closes every window ending at or before
  ``t_end`` and **drops the incomplete last window**, as
  :func:`flash_jax.binary_frames` does. Pushing all packets and flushing
  gives exactly the offline frames, start times and matches, however the
  stream was split (tested with random packetisations).

Packets must arrive in time order: an event older than the start of the open
window raises ValueError naming both timestamps. Events that are older than
the previous packet's last event but still inside the open window are sorted
in (binary frames do not depend on the order within a window).

Overload: every ``push`` searches all the windows it closed together, in
batches of at most ``max_batch`` windows, through one method
(``Localizer._search_batch``). When a single push closes more than
``max_pending`` non-empty windows (the caller fell behind and handed over a
large backlog), ``overload="raise"`` raises :class:`LocalizerOverload`
before consuming the packet and ``overload="drop_oldest"`` searches only the
newest ``max_pending`` and counts the others as dropped (no estimate, in
:attr:`LocalizerStats.dropped_windows`). Nothing is dropped silently.

Long gaps: an empty window costs no frame and no search. A run of empty
windows emits at most ``max_empty_run`` estimates (the rest are counted in
:attr:`LocalizerStats.skipped_empty`; the next estimate's ``window`` shows the
jump), so a gap of hours takes O(1) time and memory. ``max_empty_run=None``
emits every empty window (O(gap) estimates, built in bounded chunks).

Memory: the events of the open window, plus per search batch (at most
``max_batch`` windows) a bool scratch of ``W x H`` bytes and the packed frame
of each window (23 MB at the default 4,096 windows of 86x65), start times in
grids of at most ``SPAN_WINDOWS``, and the returned estimates; the
statistics are a fixed-size histogram.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from ..bits import pack_frames
from ..database import ReferenceDatabase
from ..events import EVENT_DTYPE, make_events, validate_events
from ..frames import FrameConfig, frame_pixel_index
from ..search import LAYOUTS, Index, check_query_frame_size
from ..search.checks import check_flag, check_positive
from ..windows import WindowGrid, as_window_us, whole_us

__all__ = [
    "SPAN_WINDOWS",
    "Estimate",
    "Localizer",
    "LocalizerOverload",
    "LocalizerStats",
    "as_packet",
]

#: At most this many consecutive windows per start-time grid (bounds the array of
#: :meth:`flash_jax.WindowGrid.starts_us` across a long gap).
SPAN_WINDOWS = 1 << 16

OVERLOAD_POLICIES = ("raise", "drop_oldest")

# latency histogram: log-spaced bins from 1 us to 1000 s, 1.7 % wide
_LAT_EDGES = np.geomspace(1e-6, 1e3, 1201)


class LocalizerOverload(RuntimeError):
    """A push closed more non-empty windows than ``max_pending`` with ``overload="raise"``."""


@dataclass(frozen=True, slots=True)
class Estimate:
    """The place estimate of one window.

    Attributes:
      window: window index (0 = the window starting at ``t0``).
      t_start_us: window start, float64 µs (as :func:`flash_jax.packed_frames`
        stamps it).
      index: best reference index; -1 for an empty window.
      score: its score (``S_w`` with RAC, ``S`` without; 0 for an empty window).
      indices, scores: with ``k``, the ``k`` best in rank order
        (int32 / float32 ``(k,)``; -1 / 0 for an empty window), else None.
      position: the best reference's position (float64 ``(d,)``) when the
        database has positions and the window is not empty, else None.
      active_pixels: active pixels of the window's binary frame.
      empty: True when no event fell in the window (no search was run).
      latency_s: wall time from the start of the ``push``/``flush`` call
        that closed the window to this estimate being ready.
      frame: the packed frame (uint32 ``(n_words,)``) with
        ``keep_frames=True``, else None.
    """

    window: int
    t_start_us: float
    index: int
    score: float
    active_pixels: int
    empty: bool
    latency_s: float
    indices: np.ndarray | None = None
    scores: np.ndarray | None = None
    position: np.ndarray | None = None
    frame: np.ndarray | None = None


@dataclass(frozen=True)
class LocalizerStats:
    """What a :class:`Localizer` did so far (a snapshot; see :meth:`Localizer.stats`).

    Attributes:
      windows: windows closed (estimated, skipped empty or dropped).
      estimates: estimates returned.
      searched: non-empty windows searched.
      empty_windows: empty windows (estimated or skipped).
      skipped_empty: empty windows beyond ``max_empty_run`` (no estimate).
      dropped_windows: non-empty windows dropped by ``overload="drop_oldest"``.
      events: events accepted (inside the windows' span).
      stream_s: stream time covered by the closed windows, seconds.
      busy_s: wall time spent inside ``push``/``flush``.
      elapsed_s: wall time from the start of the first call to the end of the
        last one (includes the caller's time between calls).
      windows_per_s: ``windows / busy_s``.
      real_time_factor: ``stream_s / busy_s`` (>= 1: the localiser keeps up).
      latency_p50_s, latency_p90_s, latency_p99_s: percentiles of the
        searched windows' latencies, from a log histogram (each value is
        its bin's upper edge: at most 1.7 % above the exact percentile);
        NaN before the first search.
      latency_max_s: exact maximum (NaN before the first search).
      batches: search calls.
      batch_sizes: ``{windows per search call: number of calls}``.
    """

    windows: int
    estimates: int
    searched: int
    empty_windows: int
    skipped_empty: int
    dropped_windows: int
    events: int
    stream_s: float
    busy_s: float
    elapsed_s: float
    windows_per_s: float
    real_time_factor: float
    latency_p50_s: float
    latency_p90_s: float
    latency_p99_s: float
    latency_max_s: float
    batches: int
    batch_sizes: dict

    @property
    def mean_batch(self) -> float:
        """Mean windows per search call (NaN before the first)."""
        n = sum(self.batch_sizes.values())
        return sum(k * v for k, v in self.batch_sizes.items()) / n if n else math.nan

    def as_dict(self) -> dict:
        """Plain numbers (JSON-ready); ``batch_sizes`` keys become strings."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["batch_sizes"] = {str(k): v for k, v in sorted(self.batch_sizes.items())}
        out["mean_batch"] = self.mean_batch
        return out


def as_packet(packet, *, sensor_size) -> np.ndarray:
    """A packet as a validated :data:`flash_jax.EVENT_DTYPE` array.

    Args:
      packet: a structured event array (any array :func:`flash_jax.validate_events`
        accepts: extra fields ignored, other dtypes converted), a mapping with
        keys ``t, x, y, p``, or a sequence ``(t, x, y, p)`` of arrays (as
        :func:`flash_jax.make_events` takes them).
      sensor_size: ``(width, height)``.

    Raises:
      TypeError / ValueError: as :func:`flash_jax.make_events`.
    """
    if getattr(getattr(packet, "dtype", None), "names", None) is not None:
        return validate_events(packet, sensor_size=sensor_size)
    if isinstance(packet, dict):
        missing = [k for k in "txyp" if k not in packet]
        if missing:
            raise TypeError(f"a packet mapping needs keys t, x, y, p; it lacks {missing}")
        return make_events(
            packet["t"], packet["x"], packet["y"], packet["p"], sensor_size=sensor_size
        )
    if isinstance(packet, tuple | list) and len(packet) == 4:
        return make_events(*packet, sensor_size=sensor_size)
    raise TypeError(
        "a packet must be an event array (flash_jax.EVENT_DTYPE), a mapping or a tuple "
        f"(t, x, y, p); got {type(packet).__name__}"
    )


class Localizer:
    """Streaming Flash localisation: :meth:`push` packets, get one estimate per closed window.

    Args:
      index_or_database: a :class:`flash_jax.ReferenceDatabase` (positions
        and frame config come with it; its index for ``layout``,
        :meth:`~flash_jax.ReferenceDatabase.index`, is built here, once, and
        kept by the database: ~10 s per 10^6 references for the transposed
        layout) or any search index (:class:`flash_jax.Index`: a
        :class:`~flash_jax.DenseIndex`, :class:`~flash_jax.TransposedIndex`,
        :class:`~flash_jax.HybridIndex`, :class:`~flash_jax.ShardedIndex`, or
        another object of the contract), used as built: every batch goes
        through its ``search``.
      window: window duration (µs or a string such as ``"0.125ms"``); None =
        the database's (or ``frame_config``'s) window.
      frame_config: sensor and frame size of the queries; None = the
        database's config (an index: :class:`flash_jax.FrameConfig`'s
        defaults, the DAVIS346 to 86x65). Checked against the database/index.
      rac: Reference Activity Compensation.
      k: None (the best reference) or the number of best references per
        window (``Estimate.indices`` / ``scores``).
      layout: ``"auto"``, ``"dense"`` or ``"transposed"``: the database's
        index to use (same matches, only speed differs; a given index keeps
        the layout it was built with).
      t_start: start of window 0 (integer µs); None = the first event.
      max_batch: at most this many windows per search call (1 = every window
        searched on its own, the per-query path).
      max_pending: None (no limit), or the most non-empty windows one push
        may close (see the module docstring's overload policy).
      overload: ``"raise"`` or ``"drop_oldest"`` when ``max_pending`` is exceeded.
      max_empty_run: estimates emitted per run of consecutive empty windows
        (None = all; see the module docstring's long gaps).
      keep_frames: attach each window's packed frame to its estimate.
      warm: compile the search programs of the likely batch shapes now
        (:meth:`warm_up`), so that the first estimates are as fast as the
        rest; False leaves the compilations to the first pushes.
      clock: the wall clock (seconds, monotonic); ``time.perf_counter``.

    Raises:
      TypeError / ValueError: a wrong index type, incompatible frame config,
      bad option values (each named with its value).
    """

    def __init__(
        self,
        index_or_database,
        window=None,
        *,
        frame_config: FrameConfig | None = None,
        rac: bool = True,
        k: int | None = None,
        layout: str = "auto",
        t_start=None,
        max_batch: int = 4096,
        max_pending: int | None = None,
        overload: str = "raise",
        max_empty_run: int | None = 10_000,
        keep_frames: bool = False,
        warm: bool = True,
        clock=time.perf_counter,
    ):
        db = index_or_database
        if isinstance(db, ReferenceDatabase):
            base = db.config if frame_config is None else frame_config
            self._database, n_refs = db, len(db)
            if n_refs == 0:
                raise ValueError("the reference database is empty")
        elif isinstance(db, Index):
            base = FrameConfig() if frame_config is None else frame_config
            self._database, n_refs = None, db.n_refs
        else:
            raise TypeError(
                "index_or_database must be a ReferenceDatabase or a search index "
                f"(flash_jax.Index: DenseIndex, HybridIndex, ...), got {type(db).__name__}"
            )
        if not isinstance(base, FrameConfig):
            raise TypeError(f"frame_config must be a FrameConfig, got {type(base).__name__}")
        window_us = base.window_us if window is None else as_window_us(window)
        self.config = FrameConfig(
            sensor_size=base.sensor_size, frame_size=base.frame_size, window_us=window_us
        )
        if self._database is not None:
            self._database.check_compatible(self.config)
        elif self.config.n_words != db.n_words:
            raise ValueError(
                f"{self.config.frame_size[0]}x{self.config.frame_size[1]} frames have "
                f"{self.config.n_words} words but the index holds {db.n_words}-word "
                "references; pass the frame_config the index was built with"
            )
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        if k is not None:
            k = check_positive("k", k)
            if k > n_refs:
                raise ValueError(f"k={k} exceeds the database size {n_refs}")
        if overload not in OVERLOAD_POLICIES:
            raise ValueError(f"overload must be one of {OVERLOAD_POLICIES}, got {overload!r}")
        self.rac, self.k, self.layout = check_flag("rac", rac), k, layout
        self.max_batch = check_positive("max_batch", max_batch)
        self.max_pending = (
            None if max_pending is None else check_positive("max_pending", max_pending)
        )
        self.overload = overload
        self.max_empty_run = (
            None if max_empty_run is None else check_positive("max_empty_run", max_empty_run)
        )
        self.keep_frames = bool(keep_frames)
        self._clock = clock
        self._positions = None if self._database is None else self._database.positions
        # the index is built now (a database's, once), not inside the first push
        self._index = db if self._database is None else self._database.index(layout=layout)
        check_query_frame_size(self._index, self.config.frame_size)
        num, den = self.config.window_us.numerator, self.config.window_us.denominator
        self._num, self._den = num, den
        self._t0 = None if t_start is None else whole_us("t_start", t_start)
        self._next = 0  # the open window (all windows before it are closed)
        self._buffer = np.empty(0, EVENT_DTYPE)  # accepted events of the open windows
        self._t_last = None  # newest accepted event
        self._t_seen = None  # newest event seen (accepted or before t_start)
        self._flushed = False
        self._empty_run = 0
        # statistics
        self._n = Counter()
        self._batch_sizes = Counter()
        self._lat_hist = np.zeros(len(_LAT_EDGES) + 1, np.int64)
        self._lat_max = -math.inf
        self._busy = 0.0
        self._first_call = self._last_call = None
        if warm:
            self.warm_up()

    # ------------------------------------------------------------------ public

    def warm_up(self, active_pixels=None) -> int:
        """Compile the search programs of the batch shapes this localiser will use.

        Every search call compiles once per shape (windows per call, padded;
        active pixels, padded to a bucket): without a warm-up the first
        windows of a stream wait for those compilations (about a second
        each on a 2-core CPU). This runs one search of synthetic frames per
        shape through the same call as :meth:`push` (so the index compiles
        what it will choose); the statistics are not touched.

        Args:
          active_pixels: the active-pixel counts to prepare for (ints); None:
            the database's reference popcounts from their 1st to 99.5th
            percentile (an index: 1 to 60), which the query windows of the
            same window duration resemble (a batch is padded to its largest
            window's bucket, so the top matters more than the median).

        Shapes: window counts 1 and 8, 16, ... up to the index's batch
        (:func:`flash_jax.search.transposed.batch_shapes`, capped by
        ``max_batch``), times the buckets of ``active_pixels``. A shape
        that is not prepared still works; it compiles on first use.

        Returns:
          The number of search calls run.
        """
        from ..search.transposed import TransposedIndex, batch_shapes  # noqa: PLC0415
        from ..search.transposed_programs import bucket  # noqa: PLC0415

        if active_pixels is None:
            if self._database is not None:
                lo, hi = np.percentile(self._database.popcounts, [1, 99.5])
            else:
                lo, hi = 1, 60
            active_pixels = range(max(1, int(lo)), max(1, int(math.ceil(hi))) + 1)
        n_pixels = self.config.frame_size[0] * self.config.frame_size[1]
        ks = sorted({min(bucket(int(k)), n_pixels) for k in active_pixels if int(k) > 0})
        trans = getattr(self._index, "transposed", self._index)
        if isinstance(trans, TransposedIndex):
            sizes = batch_shapes(trans, self.max_batch)
        else:
            sizes = tuple(n for n in (1, 8, 16, 32, 64) if n == 1 or n <= self.max_batch)
        fw, fh = self.config.frame_size
        calls = 0
        for k in ks:
            dense = np.zeros((max(sizes), fh * fw), bool)
            dense[:, :k] = True
            frames = pack_frames(dense.reshape(-1, fh, fw))
            for n in sizes:
                self._search_batch(frames[:n])
                calls += 1
        return calls

    @property
    def t_start(self) -> int | None:
        """Start of window 0 (µs), None until known."""
        return self._t0

    @property
    def open_window(self) -> int:
        """Index of the window that is still open (every earlier one is closed)."""
        return self._next

    def window_start(self, window: int) -> Fraction:
        """Exact start of window ``window`` (µs); needs ``t_start`` known."""
        if self._t0 is None:
            raise ValueError("the stream has no t_start yet (no event pushed, none given)")
        return self._t0 + window * self.config.window_us

    def push(self, packet) -> list[Estimate]:
        """Add a packet of events; return the estimates of the windows it closed.

        Args:
          packet: events (see :func:`as_packet`), possibly empty, any length.

        Returns:
          Estimates in window order (possibly none).

        Raises:
          ValueError: an event older than the open window (both timestamps
            named), invalid events, or a push after :meth:`flush`.
          LocalizerOverload: ``max_pending`` exceeded with ``overload="raise"``
            (the packet is not consumed).
        """
        started = self._start_call()
        try:
            events = as_packet(packet, sensor_size=self.config.sensor_size)
            if events.size == 0:
                return []
            self._check_order(events)
            newest = int(events["t"][-1])
            t_seen = newest if self._t_seen is None else max(newest, self._t_seen)
            first_packet = self._t0 is None
            if first_packet:
                self._t0 = int(events["t"][0])
            events = events[events["t"] >= self._t0]  # before window 0: ignored, as offline
            t_last = int(events["t"][-1]) if events.size else None
            if t_last is None:
                self._t_seen = t_seen
                return []
            if self._t_last is not None:
                t_last = max(t_last, self._t_last)
            # the window of the newest event stays open; every window before it is closed
            close_to = int(self._window_of(np.array([t_last]))[0])
            try:
                out = self._close(self._merged(events), close_to, started)
            except LocalizerOverload:  # the packet is not consumed: state as before
                if first_packet:
                    self._t0 = None
                raise
            self._t_seen, self._t_last = t_seen, t_last
            return out
        finally:
            self._end_call(started)

    def flush(self, *, t_end=None) -> list[Estimate]:
        """End the stream: close the windows ending at or before ``t_end``.

        The incomplete last window is dropped, as offline. After ``flush`` the
        localiser takes no more packets.

        Args:
          t_end: exclusive end of the stream (integer µs); default: the newest
            event + 1, the offline default. It must not be before the open
            window's start.

        Returns:
          The estimates of the windows it closed (none when the stream had no
          event and no ``t_start``).
        """
        started = self._start_call()
        try:
            self._check_open()
            if t_end is None:
                if self._t_last is None:
                    self._flushed = True
                    return []
                t_end = self._t_last + 1
            t_end = whole_us("t_end", t_end, exclusive_end=True)
            if self._t0 is None:
                self._flushed = True
                return []
            open_start = self.window_start(self._next)
            if t_end < open_start:
                raise ValueError(
                    f"t_end={t_end} us is before the open window, which starts at "
                    f"{float(open_start):.6g} us"
                )
            close_to = self._next + int((t_end - open_start) // self.config.window_us)
            keep = self._buffer[self._buffer["t"] < t_end]
            out = self._close(keep, close_to, started)
            self._buffer = np.empty(0, EVENT_DTYPE)  # the incomplete window: dropped
            self._flushed = True
            return out
        finally:
            self._end_call(started)

    def stats(self) -> LocalizerStats:
        """The statistics so far (a snapshot)."""
        n = self._n
        stream_s = float(self._next * self.config.window_us) / 1e6
        busy = self._busy
        elapsed = 0.0 if self._first_call is None else self._last_call - self._first_call
        pct = [self._latency_percentile(q) for q in (0.5, 0.9, 0.99)]
        return LocalizerStats(
            windows=self._next,
            estimates=n["estimates"],
            searched=n["searched"],
            empty_windows=n["empty"],
            skipped_empty=n["skipped"],
            dropped_windows=n["dropped"],
            events=n["events"],
            stream_s=stream_s,
            busy_s=busy,
            elapsed_s=elapsed,
            windows_per_s=self._next / busy if busy > 0 else math.nan,
            real_time_factor=stream_s / busy if busy > 0 else math.nan,
            latency_p50_s=pct[0],
            latency_p90_s=pct[1],
            latency_p99_s=pct[2],
            latency_max_s=self._lat_max if n["searched"] else math.nan,
            batches=sum(self._batch_sizes.values()),
            batch_sizes=dict(self._batch_sizes),
        )

    # ------------------------------------------------------------------ search

    def _search_batch(self, packed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Search all the closed windows of one batch together: the one search call.

        Args:
          packed: uint32 ``(n, n_words)`` non-empty query frames, in window order.

        Returns:
          ``(indices, scores)`` as numpy arrays, ``(n,)`` (``(n, k)`` with k).
        """
        idx, score = self._index.search(packed, k=self.k, rac=self.rac)
        return np.asarray(idx), np.asarray(score)

    # ------------------------------------------------------------------ internals

    def _start_call(self) -> float:
        now = self._clock()
        if self._first_call is None:
            self._first_call = now
        return now

    def _end_call(self, started: float) -> None:
        now = self._clock()
        self._busy += now - started
        self._last_call = now

    def _check_open(self) -> None:
        if self._flushed:
            raise ValueError("this Localizer was flushed (the stream ended); make a new one")

    def _check_order(self, events: np.ndarray) -> None:
        self._check_open()
        t_first = int(events["t"][0])
        if self._t0 is None:
            return
        open_start = self.window_start(self._next)
        late = t_first < open_start and (
            self._next > 0 or (self._t_seen is not None and t_first < self._t_seen)
        )
        if late:
            raise ValueError(
                f"event at t={t_first} us is older than the open window, which starts at "
                f"{float(open_start):.6g} us (the newest event so far: t={self._t_seen} us); "
                "packets must arrive in time order"
            )

    def _base(self, window: int) -> int:
        """The last window at or before ``window`` whose start is a whole microsecond."""
        return window - window % self._den

    def _grid(self, base: int, n_windows: int) -> WindowGrid:
        return WindowGrid(
            t_start=self._t0 + (base // self._den) * self._num,
            window_us=self.config.window_us,
            n_windows=n_windows,
        )

    def _window_of(self, t: np.ndarray) -> np.ndarray:
        """Absolute window indices of integer µs times (exact, rebased near the open window)."""
        base = self._base(self._next)
        return self._grid(base, 0).index_of(t) + base

    def _merged(self, events: np.ndarray) -> np.ndarray:
        if not self._buffer.size:
            return events
        merged = np.concatenate([self._buffer, events])
        if events.size and events["t"][0] < self._buffer["t"][-1]:
            merged = merged[np.argsort(merged["t"], kind="stable")]
        return merged

    def _close(self, buffer: np.ndarray, close_to: int, started: float) -> list[Estimate]:
        """Estimates of windows ``[self._next, close_to)``; ``buffer`` keeps the rest."""
        win = self._window_of(buffer["t"])
        n_closed = int(np.searchsorted(win, close_to, side="left"))
        closed, closed_win = buffer[:n_closed], win[:n_closed]
        busy = np.unique(closed_win)
        dropped = 0
        if self.max_pending is not None and len(busy) > self.max_pending:
            if self.overload == "raise":
                raise LocalizerOverload(
                    f"{len(busy)} non-empty windows are pending (windows {self._next} to "
                    f"{close_to - 1}), more than max_pending={self.max_pending}; push smaller "
                    "packets, raise max_pending or use overload='drop_oldest'"
                )
            dropped = len(busy) - self.max_pending
            cut = int(np.searchsorted(closed_win, busy[dropped], side="left"))
            closed, closed_win, busy = closed[cut:], closed_win[cut:], busy[dropped:]
        out: list[Estimate] = []
        cursor = self._next
        if dropped:  # the oldest windows, and the empty ones among them, give no estimate
            cursor = int(busy[0])
            self._n["dropped"] += dropped
            self._n["empty"] += cursor - self._next - dropped
            self._n["skipped"] += cursor - self._next - dropped
            self._empty_run = 0
        for b0 in range(0, len(busy), self.max_batch):
            sel = busy[b0 : b0 + self.max_batch]
            a, b = np.searchsorted(closed_win, [sel[0], sel[-1] + 1], side="left")
            _, packed, starts = self._frames(closed[a:b], closed_win[a:b])
            idx, score = self._search_batch(packed)
            ready = self._clock() - started
            self._batch_sizes[len(sel)] += 1
            self._n["searched"] += len(sel)
            self._n["events"] += int(b - a)
            self._record_latency(ready, len(sel))
            pops = np.bitwise_count(packed).sum(axis=1)
            for j, w in enumerate(sel.tolist()):
                out.extend(self._empties(cursor, w, started))
                out.append(
                    self._estimate(w, starts[j], idx[j], score[j], int(pops[j]), packed[j], ready)
                )
                self._empty_run = 0
                cursor = w + 1
        out.extend(self._empties(cursor, close_to, started))
        self._n["estimates"] += len(out)
        self._buffer = buffer[n_closed:]
        self._next = max(self._next, close_to)
        return out

    def _frames(self, events: np.ndarray, win: np.ndarray):
        """Packed frames and starts of the windows ``win`` of ``events`` hold (sorted, absolute).

        The offline rules piece by piece (the pieces of :func:`flash_jax.packed_frames`,
        which is checked equal to this in the tests): window membership by
        :meth:`WindowGrid.index_of` (``win``), pixels by :func:`flash_jax.frames.frame_pixel_index`,
        bits by :func:`flash_jax.pack_frames`, starts by :meth:`WindowGrid.starts_us`.
        """
        windows, row = np.unique(win, return_inverse=True)
        fw, fh = self.config.frame_size
        dense = np.zeros((len(windows), fh * fw), dtype=bool)
        pix = frame_pixel_index(
            events["x"],
            events["y"],
            sensor_size=self.config.sensor_size,
            frame_size=self.config.frame_size,
        )
        dense[row, pix] = True
        return windows, pack_frames(dense.reshape(-1, fh, fw)), self._starts(windows)

    def _starts(self, windows: np.ndarray) -> np.ndarray:
        """float64 starts of sorted absolute ``windows``, as the offline grid stamps them."""
        out = np.empty(len(windows), np.float64)
        i = 0
        while i < len(windows):  # rebased grids of at most SPAN_WINDOWS starts each
            base = self._base(int(windows[i]))
            j = int(np.searchsorted(windows, base + SPAN_WINDOWS, side="left"))
            n = int(windows[j - 1]) + 1 - base
            out[i:j] = self._grid(base, n).starts_us()[windows[i:j] - base]
            i = j
        return out

    def _estimate(self, w, start, idx, score, pop, frame, ready) -> Estimate:
        if self.k is None:
            best, best_score, indices, scores = int(idx), float(score), None, None
        else:
            indices, scores = np.asarray(idx, np.int32), np.asarray(score, np.float32)
            best, best_score = int(indices[0]), float(scores[0])
        return Estimate(
            window=w,
            t_start_us=float(start),
            index=best,
            score=best_score,
            active_pixels=pop,
            empty=False,
            latency_s=ready,
            indices=indices,
            scores=scores,
            position=None if self._positions is None else self._positions[best],
            frame=frame if self.keep_frames else None,
        )

    def _empties(self, a: int, b: int, started: float) -> list[Estimate]:
        """Flagged estimates of the empty windows ``[a, b)`` (bounded by ``max_empty_run``)."""
        if b <= a:
            return []
        n = b - a
        self._n["empty"] += n
        emit = (
            n
            if self.max_empty_run is None
            else max(0, min(n, self.max_empty_run - self._empty_run))
        )
        self._empty_run += n
        self._n["skipped"] += n - emit
        out = []
        words = self.config.n_words
        k = self.k
        for c0 in range(a, a + emit, SPAN_WINDOWS):
            c1 = min(a + emit, c0 + SPAN_WINDOWS)
            starts = self._starts(np.arange(c0, c1))
            ready = self._clock() - started
            for w, s in zip(range(c0, c1), starts.tolist(), strict=True):
                out.append(
                    Estimate(
                        window=w,
                        t_start_us=s,
                        index=-1,
                        score=0.0,
                        active_pixels=0,
                        empty=True,
                        latency_s=ready,
                        indices=None if k is None else np.full(k, -1, np.int32),
                        scores=None if k is None else np.zeros(k, np.float32),
                        frame=np.zeros(words, np.uint32) if self.keep_frames else None,
                    )
                )
        return out

    def _record_latency(self, latency: float, n: int) -> None:
        self._lat_hist[np.searchsorted(_LAT_EDGES, latency)] += n
        self._lat_max = max(self._lat_max, latency)

    def _latency_percentile(self, q: float) -> float:
        total = int(self._lat_hist.sum())
        if not total:
            return math.nan
        b = int(np.searchsorted(np.cumsum(self._lat_hist), math.ceil(q * total), side="left"))
        if b >= len(_LAT_EDGES):
            return self._lat_max
        return min(float(_LAT_EDGES[b]), self._lat_max)
