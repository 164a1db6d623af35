"""Metrics: Recall@N, Time-between-Correct-Matches (TCM), database subsampling, event statistics.

Conventions (the paper's):

* A **correctness array** is bool, ``correct[q]`` (top-1) or ``correct[q, j]``
  (the ``j``-th ranked answer of query ``q``, best first), as returned by
  :func:`flash_jax.ground_truth.match_is_correct`. Queries are in traverse
  (time) order.
* **Recall@N** divides by **all queries**, empty ones included
  (``denominator="all"``, the paper's). The alternative, "queries with at
  least one true match in the database" (``denominator="matchable"``, needs
  :func:`flash_jax.ground_truth.has_true_match`), is offered and labelled
  ``"recall@N (matchable)"`` wherever both appear.
* **TCM**: with ``delta_n = 1`` when query ``n = 1..N`` is correct (top-1),
  ``t_0 = 0`` and ``t_i`` the index of the ``i``-th correct query,
  ``TCM_i = t_i - t_(i-1)`` in **windows** (times the window duration for
  milliseconds). ``P(TCM = tau) = #{i : TCM_i = tau} / N`` with ``N`` = all
  queries, so the distribution sums to ``(#correct) / N``, not 1; its CDF is
  ``F(tau) = sum_{tau' <= tau} P(TCM = tau')``.
* **Window durations** are microseconds and may be fractional (15.625 us).
  They are turned into exact rationals by
  :func:`flash_jax.windows.as_window_us` (floats by their shortest decimal,
  ``15.625 -> 125/8``, ``0.1 -> 1/10``; strings may carry a unit,
  ``"0.125ms"``), and windows are those of :func:`flash_jax.windows.window_grid`,
  the same as the frames'. No window arithmetic here is done in floating point.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np

from .checks import check_int, check_positive
from .events import validate_events
from .ground_truth import match_is_correct
from .windows import as_window_us, window_grid

__all__ = [
    "SUBSAMPLING_FACTORS",
    "event_statistics",
    "recall_at_n",
    "recall_table",
    "subsampling_study",
    "tcm_cdf",
    "tcm_cdf_at",
    "tcm_cdf_at_subset",
    "tcm_cdf_subset",
    "tcm_distribution",
    "tcm_horizon_windows",
    "tcm_values",
    "tcm_values_ms",
]

#: Database subsampling factors of the paper's study: 1, 2, 4, ..., 2048.
SUBSAMPLING_FACTORS: tuple[int, ...] = tuple(2**k for k in range(12))

_DENOMINATORS = ("all", "matchable")


# --------------------------------------------------------------------------- helpers


def _check_correct(correct, *, name: str = "correct", ndim: tuple[int, ...] = (1, 2)):
    arr = np.asarray(correct)
    if arr.dtype != bool:
        if not np.issubdtype(arr.dtype, np.integer) or (
            arr.size and not np.isin(arr, [0, 1]).all()
        ):
            raise TypeError(f"{name} must be a bool (or 0/1) array, got dtype {arr.dtype}")
        arr = arr.astype(bool)
    if arr.ndim not in ndim:
        shapes = " or ".join(("(n_query,)", "(n_query, k)")[d - 1] for d in ndim)
        hint = " (pass correct[:, 0], the top-1 column)" if arr.ndim == 2 else ""
        raise ValueError(f"{name} must have shape {shapes}, got {arr.shape}{hint}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty: there are no queries to evaluate")
    return arr


# --------------------------------------------------------------------------- recall


def recall_at_n(
    correct,
    n: int = 1,
    *,
    denominator: str = "all",
    has_true_match=None,
) -> float:
    """Recall@N: the fraction of queries with a true match among their top ``n``.

    Args:
      correct: bool ``(n_query,)`` (top-1) or ``(n_query, k)`` ranked
        correctness, best first.
      n: how many top answers count (``1 <= n <= k``).
      denominator: ``"all"`` -- every query, empty ones included (the
        paper's); ``"matchable"`` -- only queries with at least one true match
        in the database (needs ``has_true_match``).
      has_true_match: bool ``(n_query,)``, from
        :func:`flash_jax.ground_truth.has_true_match`; required for
        ``"matchable"``.

    Returns:
      Recall in ``[0, 1]``.

    Raises:
      ValueError: empty input, ``n`` outside ``[1, k]``, unknown denominator,
        ``has_true_match`` missing, of the wrong length, False for a query
        marked correct, or without any True (denominator 0).
    """
    arr = _check_correct(correct)
    if arr.ndim == 1:
        arr = arr[:, None]
    n = check_int("n", n)
    if not 1 <= n <= arr.shape[1]:
        raise ValueError(
            f"n must be in [1, {arr.shape[1]}] for top-{arr.shape[1]} matches, got {n}"
        )
    if denominator not in _DENOMINATORS:
        raise ValueError(f"denominator must be one of {_DENOMINATORS}, got {denominator!r}")
    hit = arr[:, :n].any(axis=1)
    if denominator == "all":
        return float(np.count_nonzero(hit) / len(hit))
    if has_true_match is None:
        raise ValueError("denominator='matchable' needs has_true_match (bool, one per query)")
    matchable = _check_correct(has_true_match, name="has_true_match", ndim=(1,))
    if len(matchable) != len(hit):
        raise ValueError(
            f"has_true_match has {len(matchable)} entries but there are {len(hit)} queries"
        )
    if np.any(hit & ~matchable):
        q = int(np.flatnonzero(hit & ~matchable)[0])
        raise ValueError(
            f"query {q} is marked correct but has_true_match[{q}] is False "
            "(were they computed with the same tolerance and kind?)"
        )
    total = int(np.count_nonzero(matchable))
    if total == 0:
        raise ValueError("no query has a true match: the 'matchable' recall is undefined")
    return float(np.count_nonzero(hit) / total)


def recall_table(correct, ns: Sequence[int] = (1, 5), *, has_true_match=None) -> dict:
    """Recall@N for several ``n``, labelled, in both denominators where possible.

    Args:
      correct: as :func:`recall_at_n`.
      ns: the ``n`` values; each must be ``<= k``.
      has_true_match: optional bool ``(n_query,)``; when given, the
        ``"recall@N (matchable)"`` entries are added.

    Returns:
      dict with ``"recall@N"`` (all queries) for each ``n``, optionally
      ``"recall@N (matchable)"``, plus ``"n_query"`` and, when given,
      ``"n_matchable"``.
    """
    out: dict = {}
    for n in ns:
        out[f"recall@{n}"] = recall_at_n(correct, n)
        if has_true_match is not None:
            out[f"recall@{n} (matchable)"] = recall_at_n(
                correct, n, denominator="matchable", has_true_match=has_true_match
            )
    out["n_query"] = int(np.asarray(correct).shape[0])
    if has_true_match is not None:
        out["n_matchable"] = int(np.count_nonzero(has_true_match))
    return out


# --------------------------------------------------------------------------- TCM


def tcm_values(correct) -> np.ndarray:
    """TCM values in windows from the per-query (top-1) correctness sequence.

    Args:
      correct: bool ``(N,)``, queries in traverse order.

    Returns:
      int64 ``(n_correct,)``: ``TCM_i = t_i - t_(i-1)`` with ``t_0 = 0`` and
      ``t_i`` the 1-based index of the ``i``-th correct query. E.g.
      ``0,1,1,0,0,1 -> 2,1,3``. Windows after the last correct query produce
      no value (they only lower ``P`` through ``N``).

    Raises:
      ValueError: empty or not 1-D.
    """
    arr = _check_correct(correct, ndim=(1,))
    t = np.flatnonzero(arr).astype(np.int64) + 1
    return np.diff(t, prepend=np.int64(0))


def tcm_values_ms(correct, window_us) -> np.ndarray:
    """TCM values in milliseconds: :func:`tcm_values` times the window duration.

    Args:
      correct: bool ``(N,)``.
      window_us: window duration in microseconds (may be fractional).

    Returns:
      float64 ``(n_correct,)`` milliseconds.
    """
    w = as_window_us(window_us)
    return tcm_values(correct) * (w.numerator / (w.denominator * 1000.0))


def tcm_distribution(correct) -> tuple[np.ndarray, np.ndarray]:
    """The distribution ``P(TCM = tau)``, normalised by the number of queries.

    Args:
      correct: bool ``(N,)``.

    Returns:
      ``(taus, p)``: int64 ``(m,)`` the distinct TCM values in windows,
      increasing, and float64 ``(m,)`` ``P(TCM = tau) = #{i: TCM_i = tau} / N``.
      ``p.sum() == n_correct / N``. Both are empty when no query is correct.
    """
    arr = _check_correct(correct, ndim=(1,))
    taus, counts = np.unique(tcm_values(arr), return_counts=True)
    return taus.astype(np.int64), counts / len(arr)


def tcm_cdf(correct, taus=None) -> tuple[np.ndarray, np.ndarray]:
    """The CDF ``F(tau) = sum_{tau' <= tau} P(TCM = tau')``.

    Args:
      correct: bool ``(N,)``.
      taus: where to evaluate, windows (any real values, ``(m,)``); default
        the distinct TCM values (the CDF's steps).

    Returns:
      ``(taus, F)``: the evaluation points (as given, float64, or the int64
      steps) and float64 ``F(tau)`` -- non-decreasing, 0 below the smallest
      TCM, ``n_correct / N`` from the largest on.
    """
    arr = _check_correct(correct, ndim=(1,))
    values = np.sort(tcm_values(arr))
    if taus is None:
        pts = np.unique(values)
    else:
        pts = np.asarray(taus, dtype=np.float64)
        if pts.ndim != 1:
            raise ValueError(f"taus must be 1-D, got shape {pts.shape}")
        if np.isnan(pts).any():
            raise ValueError("taus holds NaN")
    cdf = np.searchsorted(values, pts, side="right") / len(arr)
    return pts, cdf


def tcm_horizon_windows(window_us, *, horizon_ms=1.0) -> int:
    """The number of whole windows within a time horizon: ``floor(horizon / window)``.

    This is exact, not a rounding choice: a TCM of ``tau`` windows lasts
    ``tau * window``, which is ``<= horizon`` iff ``tau <= floor(horizon /
    window)``. So ``F(tcm_horizon_windows(w))`` *is* the CDF of TCM in time
    evaluated at the horizon. 0.125 ms -> 8 windows; 15.625 us -> 64;
    0.75 ms -> 1 (one window of 0.75 ms is within 1 ms, two are not);
    a window longer than the horizon -> 0 (the CDF there is 0).

    Args:
      window_us: window duration, microseconds (exact, see
        :func:`flash_jax.windows.as_window_us`).
      horizon_ms: the horizon in milliseconds (read exactly the same way, > 0).

    Returns:
      int ``tau >= 0``.
    """
    w = as_window_us(window_us)
    try:
        h = as_window_us(horizon_ms) * 1000
    except (TypeError, ValueError) as err:
        raise type(err)(f"horizon_ms: {err}") from None
    return int(h // w)


def tcm_cdf_at(correct, window_us, *, horizon_ms=1.0) -> float:
    """The headline "TCM CDF at 1 ms": ``F(floor(horizon / window))``.

    The fraction of queries (of all ``N``) that are correct and come at most
    ``horizon_ms`` after the previous correct query (or the start of the
    traverse).

    Args:
      correct: bool ``(N,)`` top-1 correctness in traverse order.
      window_us: window duration in microseconds (may be fractional: 15.625).
      horizon_ms: the horizon, milliseconds (default 1 ms, the paper's).

    Returns:
      ``F(tau)`` in ``[0, n_correct / N]`` with ``tau`` from
      :func:`tcm_horizon_windows`.
    """
    tau = tcm_horizon_windows(window_us, horizon_ms=horizon_ms)
    return float(tcm_cdf(correct, [tau])[1][0])


def _check_subset(correct, positions, scored):
    arr = _check_correct(correct, ndim=(1,))
    pos = np.asarray(positions)
    if pos.dtype == bool or not np.issubdtype(pos.dtype, np.integer) or pos.shape != arr.shape:
        raise TypeError(
            f"positions must be integers of the shape of correct {arr.shape}, "
            f"got dtype {pos.dtype} shape {pos.shape}"
        )
    pos = pos.astype(np.int64)
    if pos[0] < 0 or np.any(np.diff(pos) <= 0):
        raise ValueError("positions must be >= 0 and strictly increasing (traverse order)")
    if scored is None:
        mask = np.ones(len(arr), bool)
    else:
        mask = _check_correct(scored, name="scored", ndim=(1,))
        if mask.shape != arr.shape:
            raise ValueError(f"scored has shape {mask.shape}, correct {arr.shape}")
    if not mask.any():
        raise ValueError("no query is scored")
    return arr, pos, mask


def tcm_cdf_subset(correct, positions, taus, *, scored=None) -> np.ndarray:
    """The whole-traverse TCM CDF ``F(tau)`` estimated from evaluated windows only.

    TCM is defined on the whole query sequence (``t_0`` = its start), but at
    sub-ms windows only some of its windows are evaluated. Query ``n`` adds to
    ``F(tau)`` when it is correct and the previous correct query (or ``t_0``)
    lies at most ``tau`` windows before it. That needs only the ``tau``
    windows before ``n``: evaluate them as **unscored lead-in** windows before
    each run of scored queries (:meth:`flash_jax.QuerySubset.select_with_lead_in`
    does), and the estimate is exact for the scored queries:

    ``F(tau) = #{scored n : correct[n] and TCM(n) <= tau} / #scored``

    where ``TCM(n)`` is measured on the whole traverse. Its expectation over
    randomly placed runs is the whole-traverse ``F(tau)`` (never restart
    ``t_0`` at a run's first window: that inflates a method with per-query
    hit rate ``p`` by up to ``1 / (1 - (1 - p)**tau)``, ~3x at 1 %).

    Args:
      correct: bool ``(n,)`` top-1 correctness of the evaluated windows
        (lead-in and scored), in traverse order.
      positions: int ``(n,)`` their positions in the whole query sequence
        (0 = its first window, consecutive windows differ by 1), strictly
        increasing.
      taus: int-valued horizons in windows, ``(m,)``.
      scored: bool ``(n,)``, the windows that count (numerator and
        denominator); default all.

    Returns:
      float64 ``(m,)``.

    Raises:
      ValueError: a scored correct query has no correct window within
        ``tau`` evaluated windows before it but some of the ``tau`` windows
        before it were not evaluated (the lead-in is too short: the answer is
        unknown, and guessing would bias the estimate); bad shapes.
    """
    arr, pos, mask = _check_subset(correct, positions, scored)
    pts = np.asarray(taus, dtype=np.float64).reshape(-1)
    if np.isnan(pts).any():
        raise ValueError("taus holds NaN")
    # previous evaluated hit of each window (t_0 = position -1 when there is none)
    hit_pos = np.where(arr, pos, -1)
    prev = np.concatenate([[-1], np.maximum.accumulate(hit_pos)[:-1]])
    gap = pos - prev
    # how many of the windows just before each one were evaluated
    out = np.empty(len(pts))
    for j, tau in enumerate(pts):
        t = int(np.floor(tau)) if np.isfinite(tau) else None
        if t is None:
            counted = arr & mask if tau > 0 else np.zeros_like(arr)
            out[j] = np.count_nonzero(counted) / np.count_nonzero(mask)
            continue
        counted = arr & mask & (gap <= t)
        unknown = arr & mask & (gap > t) & (pos >= t)
        if unknown.any():
            first_needed = np.searchsorted(pos, pos - t, side="left")
            n_before = np.arange(len(pos)) - first_needed
            bad = unknown & (n_before < t)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"the scored query at position {int(pos[i])} is correct, but only "
                    f"{int(n_before[i])} of the {t} windows before it were evaluated: its TCM "
                    f"<= {t} is unknown; evaluate at least {t} lead-in windows before each run"
                )
        out[j] = np.count_nonzero(counted) / np.count_nonzero(mask)
    return out


def tcm_cdf_at_subset(correct, positions, window_us, *, horizon_ms=1.0, scored=None) -> float:
    """:func:`tcm_cdf_at` of the whole traverse, from evaluated windows (:func:`tcm_cdf_subset`).

    Args:
      correct, positions, scored: as :func:`tcm_cdf_subset`.
      window_us: spacing of consecutive positions, microseconds.
      horizon_ms: the horizon, milliseconds.

    Returns:
      ``F(floor(horizon / window))``.
    """
    tau = tcm_horizon_windows(window_us, horizon_ms=horizon_ms)
    return float(tcm_cdf_subset(correct, positions, [tau], scored=scored)[0])


# --------------------------------------------------------------------------- subsampling


def subsampling_study(
    match_fn: Callable[[np.ndarray], np.ndarray],
    query_positions,
    ref_positions,
    *,
    tolerance: float,
    kind: str,
    circular: bool = False,
    factors: Iterable[int] = SUBSAMPLING_FACTORS,
) -> list[dict]:
    """Recall@1 when the database keeps only every ``factor``-th reference.

    For each factor the database is ``refs[::factor]`` (indices
    ``np.arange(0, n_ref, factor)``); the caller's method matches the queries
    against that subset. The answers are mapped back to full-database indices
    and judged with :func:`flash_jax.ground_truth.match_is_correct`
    (denominator: all queries).

    Args:
      match_fn: ``match_fn(ref_indices) -> matched``: ``ref_indices`` is int64
        ``(m,)``, increasing indices into the full database; it must return
        the top-1 answer of every query as int ``(n_query,)`` indices **into
        the subset** (``0 <= matched < m``). E.g. for Flash
        ``lambda idx: flash_match(queries, refs[idx])``.
      query_positions: ``(n_query,)`` / ``(n_query, d)``.
      ref_positions: ``(n_ref,)`` / ``(n_ref, d)``, the full database.
      tolerance: true-match tolerance (see ground_truth).
      kind: position kind (see ground_truth).
      circular: percent only, loop route.
      factors: positive ints, default 1, 2, 4, ..., 2048.

    Returns:
      One dict per factor: ``factor``, ``n_ref`` (subset size), ``recall@1``,
      ``relative_drop`` (vs the previous factor in the list,
      ``(R_prev - R) / R_prev``; NaN for the first or when ``R_prev = 0``),
      ``relative_drop_vs_full`` (vs the first factor, normally 1).

    Raises:
      TypeError: a factor that is not an integer (bools refused).
      ValueError: no factors, a factor below 1, or ``match_fn`` returns the
        wrong shape or out-of-range indices.
    """
    ref_arr = np.asarray(ref_positions)
    n_ref = len(ref_arr) if ref_arr.ndim else 0
    n_query = len(np.asarray(query_positions))
    fac = list(factors)
    if not fac:
        raise ValueError("factors is empty")
    fac = [check_positive(f"factors[{i}]", f) for i, f in enumerate(fac)]
    rows: list[dict] = []
    for f in fac:
        idx = np.arange(0, n_ref, int(f), dtype=np.int64)
        local = np.asarray(match_fn(idx))
        if local.shape != (n_query,):
            raise ValueError(
                f"match_fn returned shape {local.shape} at factor {f}; expected ({n_query},)"
            )
        if local.dtype == bool or not np.issubdtype(local.dtype, np.integer):
            raise ValueError(f"match_fn must return integer indices, got dtype {local.dtype}")
        if local.size and (local.min() < 0 or local.max() >= len(idx)):
            raise ValueError(
                f"match_fn returned indices outside [0, {len(idx)}) at factor {f}: they must "
                "index the subset it was given, not the full database"
            )
        correct = match_is_correct(
            query_positions,
            ref_positions,
            idx[local],
            tolerance=tolerance,
            kind=kind,
            circular=circular,
        )
        rows.append({"factor": int(f), "n_ref": int(len(idx)), "recall@1": recall_at_n(correct)})
    full = rows[0]["recall@1"]
    for i, row in enumerate(rows):
        prev = rows[i - 1]["recall@1"] if i else None
        row["relative_drop"] = (prev - row["recall@1"]) / prev if prev else float("nan")
        row["relative_drop_vs_full"] = (full - row["recall@1"]) / full if full else float("nan")
    return rows


# --------------------------------------------------------------------------- event statistics


def _distinct_pairs(window, pixel, n_pix: int, n_windows: int) -> int:
    """Number of distinct ``(window, pixel)`` pairs, ``0 <= pixel < n_pix``.

    One int64 key ``window * n_pix + pixel`` sorted (nearly sorted already:
    fast) when every key fits int64; beyond that (more than ~1.6e15 windows
    of 86x65 pixels) a two-key lexicographic sort, so the count never
    overflows.
    """
    if window.size == 0:
        return 0
    if n_windows <= (np.iinfo(np.int64).max - n_pix) // n_pix:
        keys = np.sort(window * n_pix + pixel)
        return int(np.count_nonzero(np.diff(keys))) + 1
    order = np.lexsort((pixel, window))
    w, p = window[order], pixel[order]
    return int(np.count_nonzero((w[1:] != w[:-1]) | (p[1:] != p[:-1]))) + 1


def event_statistics(
    events,
    window_sizes_us: Iterable,
    *,
    sensor_size: tuple[int, int],
    frame_size: tuple[int, int] = (86, 65),
    t_start=None,
    t_end=None,
) -> list[dict]:
    """Mean events and active downsampled pixels per window (the paper's event statistics table).

    The windows are exactly those of the frame builders
    (:func:`flash_jax.windows.window_grid`): half-open,
    ``[t_start + i*w, t_start + (i+1)*w)``, ``i = 0 .. n_windows - 1`` with
    ``n_windows = floor((t_end - t_start) / w)``; the incomplete last window is
    dropped, empty windows count (as zeros), events outside the complete
    windows are ignored. Window arithmetic is exact (``w`` a rational number of
    microseconds). Polarity is ignored. An event at ``(x, y)`` lands in
    downsampled pixel ``(x * W' // W, y * H' // H)`` (``frame_size = (W', H')``).

    Args:
      events: an event stream (:data:`flash_jax.EVENT_DTYPE`, sorted).
      window_sizes_us: window durations, microseconds (int, float, Fraction
        or string, see :func:`flash_jax.windows.as_window_us`; 15.625 is exact).
      sensor_size: ``(width, height)`` of the sensor, e.g. ``(346, 260)``.
      frame_size: ``(width, height)`` of the frames, default ``(86, 65)``.
      t_start: start of window 0, integer us; default the first event's
        timestamp.
      t_end: end of the recording, us (exclusive); default the last event's
        timestamp + 1, so a stream covering ``[t_start, t_start + 1000)``
        holds one complete 1 ms window.

    Returns:
      One dict per window size, in the given order: ``window_us`` (float),
      ``window_ms``, ``span_us`` (``t_end - t_start``, int), ``n_windows``,
      ``n_events`` (in complete windows), ``mean_events``,
      ``mean_active_pixels``, ``active_fraction`` (``mean_active_pixels /
      (W' * H')``). When no complete window fits (the window is longer than
      ``span_us``) ``n_windows`` is 0 and the three means are ``None``: there
      is no mean, and no NaN stands in for one.

    Raises:
      ValueError: no events and no explicit ``t_start``/``t_end``,
        ``t_end < t_start``, bad sizes.
      TypeError: not an event stream.
    """
    ev = validate_events(events, sensor_size=sensor_size)
    width, height = (int(v) for v in sensor_size)
    try:
        fw, fh = (int(v) for v in frame_size)
    except (TypeError, ValueError):
        raise TypeError(f"frame_size must be (width, height), got {frame_size!r}") from None
    if fw < 1 or fh < 1:
        raise ValueError(f"frame_size must be positive, got {frame_size!r}")
    sizes = [as_window_us(w) for w in window_sizes_us]
    if not sizes:
        raise ValueError("window_sizes_us is empty")
    t = ev["t"]
    n_pix = fw * fh
    pix = (ev["y"].astype(np.int64) * fh // height) * fw + ev["x"].astype(np.int64) * fw // width
    # t_end - t_start in µs, with window_grid's defaults and checks: 1 µs windows all fit
    span_us = window_grid(t, 1, t_start=t_start, t_end=t_end).n_windows
    rows = []
    for w in sizes:
        grid = window_grid(t, w, t_start=t_start, t_end=t_end)
        n_windows = grid.n_windows
        idx = grid.index_of(t)
        keep = (idx >= 0) & (idx < n_windows)
        n_events = int(np.count_nonzero(keep))
        n_active = _distinct_pairs(idx[keep], pix[keep], n_pix, n_windows)
        mean_ev = n_events / n_windows if n_windows else None
        mean_act = n_active / n_windows if n_windows else None
        rows.append(
            {
                "window_us": float(w),
                "window_ms": float(w / 1000),
                "span_us": span_us,
                "n_windows": n_windows,
                "n_events": n_events,
                "mean_events": mean_ev,
                "mean_active_pixels": mean_act,
                "active_fraction": None if mean_act is None else mean_act / n_pix,
            }
        )
    return rows
