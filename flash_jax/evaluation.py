"""The experiment runner: traverses x window sizes x methods -> one tidy table.

:func:`evaluate` takes a reference and a query :class:`~flash_jax.Traverse`,
a list of window sizes and a list of method names (:data:`flash_jax.METHODS`),
and returns one row per (window, method)::

    method, window_ms, window_us, recall@1, recall@5, recall@10, recall@20,
    pr_auc, recall@100%precision, recall@99%precision, chance_recall@1, tcm_cdf@<h>ms,
    n_ref, n_query, n_lead_in, n_query_windows, query_subset, query_step,
    seconds, frame_seconds

Recall@N for N in :data:`RECALL_NS` (NaN where fewer than N references or
``top_n < N``); the precision-recall columns use the best match's score as
the confidence (higher score = more confident for Flash, lower distance for
SAD/Zoom/sparse-pixel methods; :mod:`flash_jax.precision_recall`);
``chance_recall@1`` is the Recall@1 of a uniformly random answer on the
same queries (:func:`flash_jax.ground_truth.chance_recall_at_1`);
``tcm_cdf@<h>ms`` is the TCM CDF at the horizon ``horizon_ms`` (named by
:func:`tcm_column`: ``tcm_cdf@1ms`` for the paper's 1 ms).

Frames for one window size are built once and shared by all methods that
need them: for Flash-family methods a :class:`~flash_jax.ReferenceDatabase`
of the reference traverse (packed frames, window starts, positions), whose
search index is built once and reused by every Flash method of that window
(:meth:`~flash_jax.ReferenceDatabase.index`); count frames for the baselines.
The ``seconds`` column times each method's ``prepare`` and ``match``; a
Flash method after the first of a window reuses the index already built.
Ground truth is the traverses' positions at the window **starts**; a match is
correct within ``tolerance`` (units of the position kind; edge inclusive, see
:func:`flash_jax.match_is_correct`). Recall uses all evaluated queries as the
denominator (empty windows included).

Query traverses at sub-ms windows have millions of windows, so a documented
subset can be evaluated (:class:`QuerySubset`: a time range, every k-th
window, at most n evenly spaced queries, or runs of consecutive windows);
the row says which subset was used. TCM is defined on the whole query
sequence (spacing ``step * window``); before each run of scored queries,
``ceil(lead_in / spacing)`` unscored lead-in windows are evaluated too
(``n_lead_in`` in the row), so the first queries of a run are timed from the
previous correct match, and the TCM CDF column is exactly the
whole-traverse CDF restricted to the scored queries (an unbiased estimate
of it; restarting ``t_0`` at each run would inflate the CDF of low-recall methods).
Evenly spaced queries far apart (spacing > 1 ms) have a TCM CDF@1ms of 0 by
definition, so use ``blocks`` for the TCM at sub-ms windows.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .atomic import atomic_path
from .checks import check_int, check_positive
from .database import ReferenceDatabase
from .frames import DEFAULT_FRAME_SIZE, FrameConfig, count_frames, packed_frames
from .ground_truth import chance_recall_at_1, match_is_correct
from .methods import get_method
from .metrics import recall_at_n, tcm_cdf_at_subset
from .pixel_selection import mean_sampling_options
from .precision_recall import confidence, pr_summary
from .search import flash_scores
from .sequence import DEFAULT_VELOCITIES, sequence_match
from .traverse import Traverse
from .windows import as_window_us, window_grid

__all__ = [
    "PR_COLUMNS",
    "RECALL_NS",
    "TABLE_COLUMNS",
    "MEAN_COLUMNS",
    "EvaluationResult",
    "PairsResult",
    "aggregate_pairs",
    "evaluate_pairs",
    "QuerySubset",
    "QuerySelection",
    "evaluate",
    "safe_count_frames",
    "save_table",
    "tcm_column",
]

#: The N of the Recall@N columns.
RECALL_NS: tuple[int, ...] = (1, 5, 10, 20)

#: The precision-recall columns (:func:`flash_jax.precision_recall.pr_summary`).
PR_COLUMNS = ("pr_auc", "recall@100%precision", "recall@99%precision")

TABLE_COLUMNS = (
    "method",
    "window_ms",
    "window_us",
    *(f"recall@{n}" for n in RECALL_NS),
    *PR_COLUMNS,
    "chance_recall@1",
    "tcm_cdf@1ms",  # the column of the default horizon_ms=1: see tcm_column
    "n_ref",
    "n_query",
    "n_lead_in",
    "n_query_windows",
    "query_subset",
    "query_step",
    "seconds",
    "frame_seconds",
)


class QuerySelection(NamedTuple):
    """What :meth:`QuerySubset.select_with_lead_in` selects.

    Attributes:
      indices: int ``(n,)`` window indices to evaluate (lead-in and scored), increasing.
      positions: int64 ``(n,)`` their positions in the TCM sequence (see
        :meth:`QuerySubset.select_with_lead_in`).
      scored: bool ``(n,)``: counts in recall and TCM (False: lead-in only).
      step: spacing of the sequence in windows.
      runs: the runs as ``(begin, end)`` slices of the scored windows.
      lead_in: lead-in windows asked for before each run.
    """

    indices: np.ndarray
    positions: np.ndarray
    scored: np.ndarray
    step: int
    runs: list
    lead_in: int


@dataclass(frozen=True)
class QuerySubset:
    """Which query windows to evaluate.

    Selection happens in this order: the time range, then every ``step``-th
    window, then either ``blocks`` (contiguous runs) or ``max_queries``.

    Attributes:
      step: every ``step``-th window (1 = all).
      t_range_us: optional ``(t0, t1)``: only windows starting in
        ``[t0, t1)`` (µs, the query traverse's clock).
      max_queries: optional cap; if more windows remain, the step is
        enlarged so that at most ``max_queries`` evenly spaced windows remain.
      blocks: optional number of contiguous runs of ``block_size`` windows,
        evenly spread over the traverse. TCM needs consecutive queries, so
        this is the subset to use for the TCM at sub-ms windows; :func:`evaluate`
        also evaluates unscored lead-in windows before each run, so the
        TCM of a run's first queries is timed from the previous correct
        match, wherever it lies (never from the run's start), and the
        estimate is the whole-traverse CDF
        (:func:`flash_jax.metrics.tcm_cdf_subset`).
      block_size: windows per run (with ``blocks``).
      margin_s: seconds of query windows left out at each end of the
        traverse (applied before everything else). On short routes the
        first ``tolerance`` metres are a free hit for the tie rule's answer
        "reference 0" to empty queries; a margin removes that bias.
    """

    step: int = 1
    t_range_us: tuple[float, float] | None = None
    max_queries: int | None = None
    blocks: int | None = None
    block_size: int = 32
    margin_s: float = 0.0

    def __post_init__(self):
        if not (self.margin_s >= 0):
            raise ValueError(f"margin_s must be >= 0, got {self.margin_s!r}")
        for name in ("step", "block_size", "max_queries", "blocks"):
            v = getattr(self, name)
            if v is not None or name in ("step", "block_size"):
                object.__setattr__(self, name, check_positive(name, v))
        if self.blocks is not None and self.max_queries is not None:
            raise ValueError("give either blocks or max_queries, not both")
        if self.t_range_us is not None and not (self.t_range_us[0] < self.t_range_us[1]):
            raise ValueError(f"t_range_us must be (t0, t1) with t0 < t1, got {self.t_range_us}")

    def _sequence(self, starts_us: np.ndarray) -> np.ndarray:
        """Window indices after the margin and the time range (before the step)."""
        idx = np.arange(len(starts_us))
        if self.margin_s > 0 and len(starts_us):
            lo = starts_us[0] + self.margin_s * 1e6
            hi = starts_us[-1] - self.margin_s * 1e6
            idx = idx[(starts_us >= lo) & (starts_us <= hi)]
        if self.t_range_us is not None:
            t0, t1 = self.t_range_us
            idx = idx[(starts_us[idx] >= t0) & (starts_us[idx] < t1)]
        return idx

    def _scored_positions(self, n: int) -> tuple[np.ndarray, int, list[tuple[int, int]]]:
        """Scored positions in the stepped sequence of ``n`` windows, the step, the runs."""
        step = int(self.step)
        if self.blocks is not None:
            avail = len(range(0, n, step))
            size = min(self.block_size, avail)
            n_blocks = min(self.blocks, avail // size) if size else 0
            if n_blocks == 0:
                return np.zeros(0, np.int64), step, []
            firsts = np.unique(np.linspace(0, avail - size, n_blocks).round().astype(int))
            # runs may touch but never overlap: linspace spacing >= size when n_blocks*size <= n
            chosen = np.concatenate([np.arange(f, f + size) for f in firsts])
            runs = [(i * size, (i + 1) * size) for i in range(len(firsts))]
            return chosen.astype(np.int64), step, runs
        if self.max_queries is not None and math.ceil(n / step) > self.max_queries:
            step = math.ceil(n / self.max_queries)
        m = len(range(0, n, step))
        return np.arange(m, dtype=np.int64), step, [(0, m)]

    def select(self, starts_us: np.ndarray) -> tuple[np.ndarray, int, list[tuple[int, int]]]:
        """Select the scored windows from their start times.

        Returns:
          ``(indices, step, runs)``: the selected window indices (increasing),
          the spacing between consecutive selected windows within a run (in
          windows), and the runs as ``(begin, end)`` slices of ``indices``.
        """
        idx = self._sequence(np.asarray(starts_us))
        pos, step, runs = self._scored_positions(len(idx))
        return idx[::step][pos], step, runs

    def select_with_lead_in(
        self, starts_us: np.ndarray, *, window_us, lead_in_ms: float, extra_windows: int = 0
    ) -> QuerySelection:
        """The scored windows plus the unscored lead-in windows the TCM needs.

        The TCM sequence is the query windows after ``margin_s`` and
        ``t_range_us``, every ``step``-th (``t_0`` at its first window).
        Before each run of scored windows, ``ceil(lead_in_ms / (step *
        window))`` windows of that sequence are evaluated too, unscored (fewer
        at the sequence start, where ``t_0`` is known), so that the previous
        correct match of a run's first queries is seen
        (:func:`flash_jax.metrics.tcm_cdf_subset`).

        Args:
          starts_us: window start times of the query traverse.
          window_us: the window duration (exact, see :func:`flash_jax.as_window_us`).
          lead_in_ms: the largest TCM horizon to be evaluated, milliseconds (>= 0).
          extra_windows: more lead-in windows (of the sequence) on top, e.g. the
            ``L - 1`` predecessors that sequence matching of length ``L`` needs.

        Returns:
          A :class:`QuerySelection`.
        """
        if not (lead_in_ms >= 0):
            raise ValueError(f"lead_in_ms must be >= 0, got {lead_in_ms!r}")
        idx = self._sequence(np.asarray(starts_us))
        pos, step, runs = self._scored_positions(len(idx))
        seq = idx[::step]
        spacing = as_window_us(window_us) * step
        lead = math.ceil(as_window_us(lead_in_ms) * 1000 / spacing) if lead_in_ms else 0
        lead += int(extra_windows)
        evaluated = np.zeros(len(seq), bool)
        evaluated[pos] = True
        for b, e in runs:
            if e <= b:
                continue
            first = int(pos[b])
            evaluated[max(0, first - lead) : first] = True
        positions = np.flatnonzero(evaluated).astype(np.int64)
        scored = np.isin(positions, pos)
        return QuerySelection(seq[positions], positions, scored, step, runs, lead)

    def describe(self, step: int, runs: Sequence[tuple[int, int]] | None = None) -> str:
        """A label for the output table, e.g. ``'10 runs of 32 windows, every window'``.

        ``runs`` (from :meth:`select`) gives the runs actually selected, which
        are fewer or shorter than asked for when the traverse is too short.
        """
        parts = []
        if self.blocks is not None:
            n_runs, size = self.blocks, self.block_size
            if runs is not None:
                n_runs, size = len(runs), (runs[0][1] - runs[0][0] if runs else 0)
            parts.append(f"{n_runs} runs of {size} consecutive windows")
        parts.append(f"every {_ordinal(step)} window" if step > 1 else "every window")
        if self.margin_s > 0:
            parts.append(f"{self.margin_s:g} s left out at each end")
        if self.t_range_us is not None:
            parts.append(f"starting in [{self.t_range_us[0]:g}, {self.t_range_us[1]:g}) us")
        return ", ".join(parts)


def _ordinal(n: int) -> str:
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


@dataclass
class EvaluationResult:
    """What :func:`evaluate` returns.

    Attributes:
      rows: the tidy table (list of dicts with :data:`TABLE_COLUMNS`).
      correct: ``(method, window_us) -> bool (n_query,)`` top-1 correctness
        of the evaluated queries in traverse order (for TCM plots).
      matches: ``(method, window_us) -> int32 (n_query, top_n)`` best first.
      sequences: ``(method, window_us) -> (correct, positions, scored)``:
        top-1 correctness of every evaluated window (lead-in included), its
        positions in the TCM sequence and which are scored, the input of
        :func:`flash_jax.metrics.tcm_cdf_subset` (e.g. a TCM CDF curve up to
        ``lead_in_ms``).
      confidence: ``(method, window_us) -> float64 (n_query,)``: the best
        match's confidence (:func:`flash_jax.precision_recall.confidence`),
        for precision-recall curves.
      query_windows: ``window_us -> int64 (n_query,)``: the query traverse's
        window indices of the scored queries (e.g. to rebuild their frames).
    """

    rows: list[dict] = field(default_factory=list)
    correct: dict = field(default_factory=dict)
    matches: dict = field(default_factory=dict)
    sequences: dict = field(default_factory=dict)
    confidence: dict = field(default_factory=dict)
    query_windows: dict = field(default_factory=dict)


def _frames(traverse: Traverse, window, kind: str, frame_size, count_dtype, windows=None):
    common = dict(sensor_size=traverse.sensor_size, frame_size=frame_size, windows=windows)
    if kind == "binary":
        return packed_frames(traverse.events, window, **common)
    return safe_count_frames(traverse.events, window, dtype=count_dtype, **common)


def safe_count_frames(
    events, window_us, *, sensor_size, frame_size, dtype="auto", windows=None
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`flash_jax.count_frames` that never saturates silently.

    The most events of any (selected) window bounds every pixel's count. With
    ``dtype="auto"`` the frames are uint8 when that bound is <= 255 or when,
    built as uint16, no pixel exceeds 255; else uint16 (the count methods take
    uint8/uint16). With an explicit dtype
    whose maximum is below the bound, the frames are built wider and
    checked: if a pixel's count exceeds the dtype's maximum, ValueError
    (the count would have been clipped, so SAD and Zoom would compare wrong
    counts); otherwise they are cast down.

    Args:
      events: the event stream.
      window_us: window duration (exact).
      sensor_size, frame_size, windows: as :func:`flash_jax.count_frames`.
      dtype: ``"auto"``, ``uint8`` or ``uint16``.

    Returns:
      ``(frames, starts_us)`` as :func:`flash_jax.count_frames`.

    Raises:
      ValueError: a pixel count exceeds the dtype (or uint16 for ``"auto"``).
      TypeError: another dtype.
    """
    t = events["t"]
    grid = window_grid(t, window_us) if len(t) else None
    bound = 0
    if grid is not None and grid.n_windows:
        w = grid.index_of(t)
        w = w[(w >= 0) & (w < grid.n_windows)]
        per_window = np.bincount(w, minlength=grid.n_windows)
        if windows is not None:
            per_window = per_window[np.asarray(windows, dtype=np.int64)]
        bound = int(per_window.max()) if per_window.size else 0
    auto = isinstance(dtype, str) and dtype == "auto"
    if auto:
        want = np.dtype(np.uint8 if bound <= 255 else np.uint16)
    else:
        want = np.dtype(dtype)
        if want not in (np.dtype(np.uint8), np.dtype(np.uint16)):
            raise TypeError(f"count_dtype must be 'auto', uint8 or uint16, got {dtype!r}")
    cap = int(np.iinfo(want).max)
    common = dict(sensor_size=sensor_size, frame_size=frame_size, windows=windows)
    if bound <= cap:
        frames, starts = count_frames(events, window_us, dtype=want, **common)
        if auto and want == np.uint16 and (frames.max() if frames.size else 0) <= 255:
            frames = frames.astype(np.uint8)  # the window bound was loose: no pixel needs 16 bits
        return frames, starts
    wide = np.uint16 if bound <= 65535 else np.uint32
    frames, starts = count_frames(events, window_us, dtype=wide, **common)
    top = int(frames.max()) if frames.size else 0
    if top > cap:
        raise ValueError(
            f"a pixel of a {float(as_window_us(window_us)):g} us count frame holds {top} events, "
            f"more than {want.name} can hold ({cap}): counts would be clipped; "
            + (
                "use count_dtype='auto' or uint16"
                if want == np.uint8 and top <= 65535
                else "use shorter windows or a smaller frame_size"
            )
        )
    return frames.astype(want), starts


def tcm_column(horizon_ms: float) -> str:
    """The name of the TCM CDF column of a horizon: ``"tcm_cdf@1ms"`` for 1 ms."""
    return f"tcm_cdf@{float(horizon_ms):g}ms"


class _WindowQueries(NamedTuple):
    """The query windows of one window size: the whole grid's count and the selection."""

    n_windows: int
    chosen: QuerySelection


class _WindowFrames(NamedTuple):
    """One window size's frames of one kind: the references as a method takes them
    (a :class:`~flash_jax.ReferenceDatabase` for Flash, count frames otherwise), the
    reference frames and starts, and the selected query frames and starts."""

    refs: object
    ref_frames: np.ndarray
    ref_starts: np.ndarray
    query_frames: np.ndarray
    query_starts: np.ndarray


def evaluate(
    reference: Traverse,
    query: Traverse,
    *,
    windows: Sequence,
    methods: Sequence[str] = ("flash",),
    tolerance: float,
    frame_size=DEFAULT_FRAME_SIZE,
    query_subset: QuerySubset = QuerySubset(),
    top_n: int = 20,
    horizon_ms: float = 1.0,
    lead_in_ms: float | None = None,
    count_dtype="auto",
    method_options: dict | None = None,
    sequence_length: int | None = None,
    velocities: Sequence = DEFAULT_VELOCITIES,
    progress: Callable[[str], None] | None = None,
) -> EvaluationResult:
    """Evaluate every method at every window size on a reference/query pair.

    Per window size, in steps: select the query windows
    (:func:`_select_queries`), build the window's frames and database once per
    frame kind (:func:`_window_frames`), run each method (:func:`_run_method`,
    and :func:`_run_sequence` for its sequence-matched row) and build its row
    (:func:`_row`, the one row builder).

    Args:
      reference: the reference traverse (the database).
      query: the query traverse (same route, another time).
      windows: window durations (µs numbers or strings such as ``"0.125ms"``).
      methods: names from :data:`flash_jax.METHODS`.
      tolerance: ground-truth tolerance in the unit of the positions' kind
        (metres, percent, frames).
      frame_size: ``(width, height)`` of the frames.
      query_subset: which query windows to evaluate (see :class:`QuerySubset`).
      top_n: how many matches to keep per query (for Recall@N; a
        ``recall@N`` column with ``N > top_n`` is NaN).
      horizon_ms: horizon of the TCM CDF column (1 ms in the paper), which
        is named after it (:func:`tcm_column`: ``tcm_cdf@1ms``).
      lead_in_ms: unscored lead-in before each run of queries, milliseconds
        (default ``horizon_ms``): the TCM CDF is exact up to this horizon
        (see :meth:`QuerySubset.select_with_lead_in`).
      count_dtype: dtype of count frames: ``"auto"`` (uint8 when no window
        holds more than 255 events, else uint16) or an explicit uint8/uint16;
        counts are never clipped silently: a count above the dtype raises
        (:func:`safe_count_frames`).
      method_options: optional ``name -> dict`` of options for
        :func:`flash_jax.get_method` (e.g. the number of pixels). The
        mean-sampling method's ``exclusion_radius`` and ``outlier_value``
        default to :func:`flash_jax.pixel_selection.mean_sampling_options`
        of the frame size, window and sensor (the original's 7 px and 0.01
        scaled: 1.74 px on 86x65 DAVIS346 frames).
      sequence_length: optional ``L >= 2``: also report every method after
        sequence matching of length ``L`` (:mod:`flash_jax.sequence`), as
        rows named ``"<method>+seq<L>"`` (e.g. ``flash+seq10``); ``L - 1``
        more lead-in windows are evaluated before each run so that every
        scored query has its whole sequence.
      velocities: the velocity ratios of sequence matching.
      progress: called with a short label after each (window, method).

    Returns:
      An :class:`EvaluationResult`.

    Raises:
      ValueError: different sensors or position kinds, unknown methods,
        no complete window, empty method or window lists.
    """
    if reference.sensor_size != query.sensor_size:
        raise ValueError(
            f"reference sensor {reference.sensor_size} differs from query sensor "
            f"{query.sensor_size}"
        )
    if reference.positions.kind != query.positions.kind:
        raise ValueError(
            f"reference positions are {reference.positions.kind!r} but query positions are "
            f"{query.positions.kind!r}"
        )
    if not windows or not methods:
        raise ValueError("give at least one window size and one method")
    options = dict(method_options or {})
    resolved = {name: get_method(name, **options.get(name, {})) for name in methods}
    seq_len = None
    if sequence_length is not None:
        seq_len = check_int("sequence_length (1 is the plain method)", sequence_length, minimum=2)
    lead = horizon_ms if lead_in_ms is None else lead_in_ms
    if lead < horizon_ms:
        raise ValueError(f"lead_in_ms={lead_in_ms} is shorter than horizon_ms={horizon_ms}")
    truth = _GroundTruth(reference, query, tolerance, horizon_ms)
    result = EvaluationResult()
    for window in windows:
        w = as_window_us(window)
        queries = _select_queries(query, w, query_subset, lead_in_ms=lead, seq_len=seq_len)
        frames: dict[str, _WindowFrames] = {}
        chance = None  # the same queries and references for every method of a window
        for name, base in resolved.items():
            method = _method_for_window(name, base, w, frame_size, reference, options)
            t0 = time.perf_counter()
            if method.frames not in frames:
                frames[method.frames] = _window_frames(
                    reference, query, w, method.frames, frame_size, count_dtype, queries
                )
            data = frames[method.frames]
            t_build = time.perf_counter() - t0
            k = min(top_n, len(data.ref_frames))
            idx, best, index, seconds = _run_method(method, data, k, queries.chosen.scored)
            evaluated, q_pos, r_pos = truth.correctness(data, idx)
            if chance is None:
                chance = truth.chance(q_pos[queries.chosen.scored], r_pos)
            common = dict(
                window_us=w, k=k, queries=queries, query_subset=query_subset,
                n_ref=len(data.ref_frames), chance=chance, frame_seconds=t_build,
            )  # fmt: skip
            conf = confidence(best, higher_is_better=method.higher_is_better)
            chosen = queries.chosen
            row = _row(
                name, truth, evaluated, chosen.positions, chosen.scored, conf,
                seconds=seconds, **common,
            )  # fmt: skip
            _record(result, name, w, row, idx, evaluated, chosen.positions, chosen.scored, conf)
            result.query_windows[float(w)] = np.asarray(chosen.indices[chosen.scored], np.int64)
            if seq_len:  # the same method after sequence matching: one more row
                seq = _run_sequence(method, index, data, chosen, q_pos, r_pos, k, truth,
                                    length=seq_len, velocities=velocities)  # fmt: skip
                s_idx, s_eval, s_positions, s_scored, s_conf, s_seconds = seq
                seq_name = f"{name}+seq{seq_len}"
                s_row = _row(
                    seq_name, truth, s_eval, s_positions, s_scored, s_conf,
                    seconds=seconds + s_seconds, **common,
                )  # fmt: skip
                _record(result, seq_name, w, s_row, s_idx, s_eval, s_positions, s_scored, s_conf)
            if progress is not None:
                progress(f"{name} @ {float(w) / 1000:g} ms")
    return result


def _method_for_window(name: str, method, window_us, frame_size, reference, options):
    """The method as evaluated at this window: the mean-sampling method gets the original
    sampler's radius and hot-pixel weight scaled to these frames and this window (unless
    given in ``options``)."""
    if getattr(method, "selection", "all") != "mean-sampling":
        return method
    scaled = mean_sampling_options(
        frame_size, window_us=window_us, sensor_size=reference.sensor_size
    )
    return get_method(name, **{**scaled, **options.get(name, {})})


def _select_queries(query: Traverse, window_us, subset: QuerySubset, *, lead_in_ms, seq_len):
    """Step 1: the query windows to evaluate (lead-in and scored) of one window size.

    Only the selected windows are built later (a sub-ms query traverse has
    millions of windows; count frames of all of them would not fit).

    Raises:
      ValueError: no complete window in the query traverse, or a subset that
        selects none.
    """
    grid = window_grid(query.events["t"], window_us) if len(query.events) else None
    n_windows = grid.n_windows if grid is not None else 0
    if n_windows == 0:
        raise ValueError(f"no complete {float(window_us)} us window in the query traverse")
    chosen = subset.select_with_lead_in(
        grid.starts_us(),
        window_us=window_us,
        lead_in_ms=lead_in_ms,
        extra_windows=(seq_len - 1) if seq_len else 0,
    )
    if not chosen.scored.any():
        raise ValueError(f"the query subset selects no window ({subset})")
    return _WindowQueries(n_windows, chosen)


def _window_frames(reference, query, window_us, kind, frame_size, count_dtype, queries):
    """Step 2: the window's frames of one kind, and for Flash its reference database.

    The database (:class:`~flash_jax.ReferenceDatabase`) is what every Flash
    method of the window searches: its index is built once and shared.

    Raises:
      ValueError: no complete window in the reference traverse.
    """
    ref_f, ref_t = _frames(reference, window_us, kind, frame_size, count_dtype)
    if len(ref_f) == 0:
        raise ValueError(f"no complete {float(window_us)} us window in the reference traverse")
    q_f, q_t = _frames(
        query, window_us, kind, frame_size, count_dtype, windows=queries.chosen.indices
    )
    refs = ref_f
    if kind == "binary":
        config = FrameConfig(
            sensor_size=reference.sensor_size, frame_size=frame_size, window_us=window_us
        )
        refs = ReferenceDatabase.from_frames(
            ref_f,
            ref_t,
            config=config,
            positions=reference.positions,
            metadata={"traverse": reference.name},
        )
    return _WindowFrames(refs, ref_f, ref_t, q_f, q_t)


def _run_method(method, data: _WindowFrames, k: int, scored: np.ndarray):
    """Step 3: one method's ``k`` best matches of every selected query, timed.

    Returns ``(indices (n, k), best score of each scored query, the index,
    seconds)``; the seconds are its ``prepare`` (a Flash method after the
    first of a window reuses the database's index) and ``match``.
    """
    t0 = time.perf_counter()
    index = method.prepare(data.refs)
    idx, scores = method.match(index, data.query_frames, k=k)
    idx = np.asarray(idx)
    best = np.asarray(scores)[scored, 0]
    return idx, best, index, time.perf_counter() - t0


def _run_sequence(method, index, data, chosen, q_pos, r_pos, k, truth, *, length, velocities):
    """Step 3 for ``"<method>+seq<L>"``: sequence matching of the method's score rows.

    Returns ``(indices, correct, positions, scored, confidence, seconds)`` of
    the windows whose whole sequence was evaluated.

    Raises:
      ValueError: a scored query lacks its sequence (lead-in too short).
    """
    t0 = time.perf_counter()
    known, s_idx, s_score = sequence_match(
        _score_rows(method, index, data.ref_frames, data.query_frames),
        chosen.positions,
        length=length,
        higher_is_better=method.higher_is_better,
        velocities=velocities,
        step=chosen.step,
        k=k,
    )
    seconds = time.perf_counter() - t0
    s_eval = match_is_correct(
        q_pos[known], r_pos, s_idx, tolerance=truth.tolerance, kind=truth.kind
    )
    s_scored = chosen.scored[known]
    if np.count_nonzero(s_scored) != np.count_nonzero(chosen.scored):
        raise ValueError("a scored query lacks its sequence (lead-in too short)")
    s_conf = confidence(s_score[s_scored, 0], higher_is_better=method.higher_is_better)
    return s_idx, s_eval, chosen.positions[known], s_scored, s_conf, seconds


class _GroundTruth:
    """The traverses' positions and the tolerance: which answers are correct."""

    def __init__(self, reference: Traverse, query: Traverse, tolerance: float, horizon_ms):
        self.reference, self.query = reference, query
        self.tolerance, self.kind = tolerance, reference.positions.kind
        self.horizon_ms = horizon_ms

    def correctness(self, data: _WindowFrames, idx: np.ndarray):
        """``(correct (n, k), query positions, reference positions)`` of the answers ``idx``."""
        q_pos = self.query.positions.at(data.query_starts)
        r_pos = self.reference.positions.at(data.ref_starts)
        ok = match_is_correct(q_pos, r_pos, idx, tolerance=self.tolerance, kind=self.kind)
        return ok, q_pos, r_pos

    def chance(self, q_pos, r_pos) -> float:
        return chance_recall_at_1(q_pos, r_pos, tolerance=self.tolerance, kind=self.kind)


def _row(
    name, truth: _GroundTruth, evaluated, positions, scored, conf, *, window_us, k,
    queries: _WindowQueries, query_subset: QuerySubset, n_ref, chance, seconds, frame_seconds,
) -> dict:  # fmt: skip
    """Step 4: the table row of one method at one window (:data:`TABLE_COLUMNS`).

    ``evaluated``: bool ``(n, k)`` correctness of every evaluated window
    (lead-in included), ``positions`` their TCM positions, ``scored`` which
    count, ``conf`` the scored queries' confidences.
    """
    correct = evaluated[scored]
    step = queries.chosen.step
    return {
        "method": name,
        "window_ms": float(window_us) / 1000.0,
        "window_us": float(window_us),
        "recall@1": recall_at_n(correct, 1),
        **{f"recall@{n}": recall_at_n(correct, n) if k >= n else float("nan") for n in RECALL_NS},
        **pr_summary(correct[:, 0], conf),
        "chance_recall@1": chance,
        tcm_column(truth.horizon_ms): tcm_cdf_at_subset(
            evaluated[:, 0], positions, window_us * step, horizon_ms=truth.horizon_ms, scored=scored
        ),
        "n_ref": int(n_ref),
        "n_query": int(np.count_nonzero(scored)),
        "n_lead_in": int(np.count_nonzero(~queries.chosen.scored)),
        "n_query_windows": int(queries.n_windows),
        "query_subset": query_subset.describe(step, queries.chosen.runs),
        "query_step": int(step),
        "seconds": seconds,
        "frame_seconds": frame_seconds,
    }


def _record(
    result: EvaluationResult, name, window_us, row, idx, evaluated, positions, scored, conf
):
    """The row and the per-query arrays of one method at one window, into ``result``."""
    key = (name, float(window_us))
    result.rows.append(row)
    result.correct[key] = evaluated[scored][:, 0]
    result.matches[key] = idx[scored]
    result.sequences[key] = (evaluated[:, 0], positions, scored)
    result.confidence[key] = conf


#: Columns averaged over traverse pairs by :func:`aggregate_pairs` (with the default
#: horizon; the TCM CDF column of another horizon is averaged under its own name).
MEAN_COLUMNS = (*(f"recall@{n}" for n in RECALL_NS), *PR_COLUMNS, "chance_recall@1", "tcm_cdf@1ms")


@dataclass
class PairsResult:
    """What :func:`evaluate_pairs` returns.

    Attributes:
      pairs: the ``(reference name, query name)`` of each pair, in order.
      results: one :class:`EvaluationResult` per pair.
      rows: every pair's rows, each with ``pair`` (``"ref -> query"``),
        ``reference`` and ``query`` added (the per-pair table).
      summary: :func:`aggregate_pairs` of ``rows`` (the mean table).
    """

    pairs: list[tuple[str, str]]
    results: list[EvaluationResult]
    rows: list[dict]
    summary: list[dict]


def aggregate_pairs(rows: Sequence[Mapping]) -> list[dict]:
    """The mean over traverse pairs of each (method, window) of a per-pair table.

    Args:
      rows: rows of :attr:`PairsResult.rows` (keys ``method``, ``window_us``,
        ``pair`` and the :data:`MEAN_COLUMNS`).

    Returns:
      One row per (method, window), in first-seen order: ``method``,
      ``window_ms``, ``window_us``, ``n_pairs``, ``pairs`` (``"; "``-joined)
      and the plain mean of every :data:`MEAN_COLUMNS` entry over the pairs
      (the TCM CDF column under the name its rows carry, :func:`tcm_column`)
      (NaN when a pair's value is NaN, e.g. ``recall@20`` with fewer than 20
      references: a mean over some pairs only would not be comparable).
    """
    groups: dict[tuple, list[Mapping]] = {}
    for r in rows:
        groups.setdefault((r["method"], float(r["window_us"])), []).append(r)
    out = []
    for (method, w), items in groups.items():
        row = {
            "method": method,
            "window_ms": w / 1000.0,
            "window_us": w,
            "n_pairs": len(items),
            "pairs": "; ".join(str(r.get("pair", "")) for r in items),
        }
        tcm = [c for c in dict.fromkeys(c for r in items for c in r) if c.startswith("tcm_cdf@")]
        for c in (*(c for c in MEAN_COLUMNS if not c.startswith("tcm_cdf@")), *tcm):
            values = [float(r[c]) for r in items if c in r]
            row[f"mean_{c}"] = float(np.mean(values)) if values else float("nan")
        out.append(row)
    return out


def evaluate_pairs(pairs: Sequence[tuple[Traverse, Traverse]], **options) -> PairsResult:
    """:func:`evaluate` on several (reference, query) traverse pairs, per pair and averaged.

    The paper's tables average over traverse pairs; every pair is evaluated
    with the same options, one after the other (memory: one pair's frames at
    a time).

    Args:
      pairs: ``(reference, query)`` :class:`~flash_jax.Traverse` pairs (>= 1).
      **options: keyword options of :func:`evaluate` (``windows``,
        ``methods``, ``tolerance``...). ``progress`` labels get the pair's
        index prefixed.

    Returns:
      A :class:`PairsResult`.

    Raises:
      ValueError: no pair, or pairs of different position kinds (their
        tolerances would not mean the same), and as :func:`evaluate`.
    """
    pairs = list(pairs)
    if not pairs:
        raise ValueError("give at least one (reference, query) pair")
    kinds = {ref.positions.kind for ref, _ in pairs}
    if len(kinds) > 1:
        raise ValueError(f"the pairs mix position kinds {sorted(kinds)}: one tolerance cannot fit")
    progress = options.pop("progress", None)
    results, rows, names = [], [], []
    for i, (ref, qry) in enumerate(pairs):
        label = f"{ref.name} -> {qry.name}"
        cb = None if progress is None else (lambda text, i=i: progress(f"pair {i + 1}: {text}"))
        res = evaluate(ref, qry, progress=cb, **options)
        results.append(res)
        names.append((ref.name, qry.name))
        rows += [{"pair": label, "reference": ref.name, "query": qry.name, **r} for r in res.rows]
    return PairsResult(names, results, rows, aggregate_pairs(rows))


def _score_rows(method, prepared, ref_frames, query_frames):
    """``rows(j)``: the method's single-window scores of queries ``j`` against all references."""
    n_ref = len(ref_frames)
    if method.frames == "binary":
        return lambda j: flash_scores(query_frames[j], ref_frames, rac=method.rac)

    def rows(j):
        idx, sc = method.match(prepared, query_frames[j], k=n_ref)
        out = np.empty((len(j), n_ref))
        np.put_along_axis(out, np.asarray(idx, dtype=np.int64), np.asarray(sc, np.float64), 1)
        return out

    return rows


def save_table(rows: Sequence[dict], path) -> Path:
    """Write a tidy table as CSV (``.csv``) or JSON (anything else), atomically."""
    path = Path(path)
    if any(not isinstance(r, Mapping) for r in rows):
        raise TypeError("a table is a sequence of dicts (one per row)")
    rows = [dict(r) for r in rows]
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".csv":
            columns = list(dict.fromkeys(k for r in rows for k in r))
            with open(tmp, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=columns)
                writer.writeheader()
                writer.writerows(rows)
        else:
            clean = [{k: _json_value(v) for k, v in r.items()} for r in rows]
            with open(tmp, "w") as f:
                json.dump(clean, f, indent=2, default=_json_default, allow_nan=False)
                f.write("\n")
    return path


def _json_value(value):
    if isinstance(value, float | np.floating) and not np.isfinite(value):
        return None  # JSON has no NaN
    return value


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
