"""Ground truth: is a matched reference a true match for its query?

Correctness is evaluated from the **matched indices** and the positions of the
frames, never from an ``(n_query, n_ref)`` matrix: :func:`match_is_correct`
gathers the positions of the matched references, so its memory is
``O(n_query x k)`` for top-``k`` matches, whatever the size of the database.
:func:`has_true_match` (does a query have *any* true match in the database?,
the alternative Recall denominator) sorts the references once and searches
them, so its memory is ``O(n_query + n_ref)`` plus a bounded work chunk.

Positions are plain arrays, one row per frame: ``(n,)`` or ``(n, d)`` float64
(evaluate :meth:`flash_jax.Positions.at` at the frame timestamps to get them).
Their ``kind`` (:data:`GROUND_TRUTH_KINDS`, the same names as
:data:`flash_jax.traverse.POSITION_KINDS`) says how distance is measured:

* ``"metres"`` -- Euclidean distance in metres, any ``d >= 1``;
* ``"latlon"`` -- WGS84 latitude, longitude in **degrees**, ``d = 2``; the
  distance is the great-circle (haversine) distance in metres on a sphere of
  the mean Earth radius :data:`EARTH_RADIUS_M` = 6,371,008.8 m (IUGG). Its
  error against the WGS84 ellipsoid is below 0.5 %, i.e. < 0.35 m at the
  70 m Brisbane-Event-VPR tolerance;
* ``"percent"`` -- route progress in percent, ``d = 1``; the distance is the
  absolute difference in percentage points, or with ``circular=True`` (a loop
  route whose 100 % is its 0 %) the shorter way round the loop,
  ``min(|a - b| mod 100, 100 - |a - b| mod 100)``;
* ``"frame"`` -- a frame/place index, ``d = 1``; the distance is ``|i - j|``
  and the tolerance is ``k`` frames.

**A match exactly at the tolerance is correct** (``distance <= tolerance``).
So that a distance that is mathematically equal to the tolerance is not lost
to floating-point rounding (``|10.3 - 8.3| = 2.0000000000000018`` in float64),
the comparison for the real-valued kinds is
``distance <= tolerance * (1 + 1e-9)`` (:data:`RELATIVE_SLACK`; 70 nm at
70 m). Frame distances are compared exactly.
"""

from __future__ import annotations

import numpy as np

from .checks import check_bool, check_number, check_positive

__all__ = [
    "EARTH_RADIUS_M",
    "GROUND_TRUTH_KINDS",
    "RELATIVE_SLACK",
    "chance_recall_at_1",
    "distance",
    "has_true_match",
    "haversine_m",
    "match_is_correct",
]

#: Mean Earth radius in metres (IUGG, ``R_1 = (2a + b) / 3``), used by the haversine.
EARTH_RADIUS_M: float = 6371008.8

#: Kinds of positions understood here (same names as ``traverse.POSITION_KINDS``).
GROUND_TRUTH_KINDS = ("metres", "latlon", "percent", "frame")

#: Relative slack of the ``distance <= tolerance`` test for real-valued kinds.
RELATIVE_SLACK: float = 1e-9

_PERIOD_PERCENT = 100.0
_DEFAULT_WORK = 1 << 22  # candidate (query, ref) pairs examined at once


# --------------------------------------------------------------------------- validation


def _check_kind(kind, circular: bool) -> str:
    if not isinstance(kind, str) or kind not in GROUND_TRUTH_KINDS:
        raise ValueError(f"kind must be one of {GROUND_TRUTH_KINDS}, got {kind!r}")
    circular = check_bool("circular", circular)
    if circular and kind != "percent":
        raise ValueError(f"circular=True is only meaningful for kind='percent', got kind={kind!r}")
    return kind


def _check_positions(name: str, positions, kind: str) -> np.ndarray:
    arr = np.asarray(positions)
    if arr.dtype == bool or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise TypeError(f"{name} must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] == 0:
        raise ValueError(f"{name} must have shape (n,) or (n, d) with d >= 1, got {arr.shape}")
    if len(arr) == 0:
        raise ValueError(f"{name} is empty (need at least one position)")
    if not np.all(np.isfinite(arr)):
        row = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
        raise ValueError(f"{name}[{row}] = {arr[row].tolist()} is not finite (NaN or inf)")
    need = {"latlon": 2, "percent": 1, "frame": 1}.get(kind)
    if need is not None and arr.shape[1] != need:
        raise ValueError(f"{kind} positions need {need} column(s), {name} has shape {arr.shape}")
    if kind == "latlon" and np.any(np.abs(arr[:, 0]) > 90):
        row = int(np.flatnonzero(np.abs(arr[:, 0]) > 90)[0])
        raise ValueError(
            f"{name}[{row}] has latitude {arr[row, 0]} outside [-90, 90] degrees "
            "(latlon positions are (latitude, longitude))"
        )
    return arr


def _check_pair(query_positions, ref_positions, kind: str) -> tuple[np.ndarray, np.ndarray]:
    q = _check_positions("query_positions", query_positions, kind)
    r = _check_positions("ref_positions", ref_positions, kind)
    if q.shape[1] != r.shape[1]:
        raise ValueError(
            f"query and reference positions differ in dimension: "
            f"{q.shape[1]} vs {r.shape[1]} columns"
        )
    return q, r


# --------------------------------------------------------------------------- distances


def haversine_m(a, b) -> np.ndarray:
    """Great-circle distance in metres between (lat, lon) points, element-wise.

    Args:
      a: ``(..., 2)`` latitude, longitude in degrees.
      b: ``(..., 2)`` latitude, longitude in degrees (broadcast against ``a``).

    Returns:
      float64 ``(...)`` distances in metres on a sphere of radius
      :data:`EARTH_RADIUS_M`.
    """
    a = np.radians(np.asarray(a, dtype=np.float64))
    b = np.radians(np.asarray(b, dtype=np.float64))
    dlat = b[..., 0] - a[..., 0]
    dlon = b[..., 1] - a[..., 1]
    h = np.sin(dlat / 2) ** 2 + np.cos(a[..., 0]) * np.cos(b[..., 0]) * np.sin(dlon / 2) ** 2
    return 2.0 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


def _distance(q: np.ndarray, r: np.ndarray, kind: str, circular: bool) -> np.ndarray:
    """Element-wise distance of broadcastable ``(..., d)`` positions -> ``(...)``."""
    if kind == "latlon":
        return haversine_m(q, r)
    if kind == "metres":
        if q.shape[-1] == 1:
            return np.abs(q[..., 0] - r[..., 0])
        return np.sqrt(np.sum((q - r) ** 2, axis=-1))
    d = np.abs(q[..., 0] - r[..., 0])
    if circular:
        d = np.mod(d, _PERIOD_PERCENT)
        d = np.minimum(d, _PERIOD_PERCENT - d)
    return d


def _within(d: np.ndarray, tol: float, kind: str) -> np.ndarray:
    if kind == "frame":
        return d <= tol
    return d <= tol * (1.0 + RELATIVE_SLACK)


def distance(a, b, *, kind: str, circular: bool = False) -> np.ndarray:
    """Distance between paired positions, in the unit of ``kind``.

    Args:
      a: positions ``(n,)`` or ``(n, d)``.
      b: positions of the same shape.
      kind: one of :data:`GROUND_TRUTH_KINDS`.
      circular: percent only -- measure around a loop route.

    Returns:
      float64 ``(n,)``: metres (metres, latlon), percentage points (percent)
      or frames (frame).

    Raises:
      ValueError: unknown kind, mismatched shapes, non-finite positions.
    """
    kind = _check_kind(kind, circular)
    a, b = _check_pair(a, b, kind)
    if len(a) != len(b):
        raise ValueError(f"a and b need the same number of rows, got {len(a)} and {len(b)}")
    return _distance(a, b, kind, circular)


# --------------------------------------------------------------------------- correctness


def match_is_correct(
    query_positions,
    ref_positions,
    matched,
    *,
    tolerance: float,
    kind: str,
    circular: bool = False,
) -> np.ndarray:
    """Whether each matched reference lies within ``tolerance`` of its query.

    Args:
      query_positions: ``(n_query,)`` or ``(n_query, d)`` positions of the
        queries (see the module docstring for ``d`` per kind).
      ref_positions: ``(n_ref,)`` or ``(n_ref, d)`` positions of the references.
      matched: integer indices into the references, ``(n_query,)`` (top-1) or
        ``(n_query, k)`` (top-``k``, best first); ``matched[q, j]`` is the
        ``j``-th answer for query ``q``.
      tolerance: maximum distance of a true match, in the unit of ``kind``
        (metres, percentage points or frames); ``>= 0``. Exactly at the
        tolerance counts as correct.
      kind: one of :data:`GROUND_TRUTH_KINDS`.
      circular: percent only -- the route is a loop (100 % meets 0 %).

    Returns:
      bool array of the shape of ``matched``: ``correct[q, j]`` is True when
      reference ``matched[q, j]`` is within tolerance of query ``q``.

    Raises:
      ValueError: unknown kind, negative/non-finite tolerance, non-finite
        positions, ``len(matched) != n_query``, indices outside
        ``[0, n_ref)``, ``circular`` with a kind other than percent.
      TypeError: non-integer ``matched`` or non-numeric positions.
    """
    kind = _check_kind(kind, circular)
    tol = check_number("tolerance", tolerance, minimum=0)
    q, r = _check_pair(query_positions, ref_positions, kind)
    idx = np.asarray(matched)
    if idx.dtype == bool or not np.issubdtype(idx.dtype, np.integer):
        raise TypeError(f"matched must hold integer reference indices, got dtype {idx.dtype}")
    if idx.ndim not in (1, 2):
        raise ValueError(f"matched must have shape (n_query,) or (n_query, k), got {idx.shape}")
    if idx.shape[0] != len(q):
        raise ValueError(f"matched has {idx.shape[0]} rows but there are {len(q)} query positions")
    if idx.size and (idx.min() < 0 or idx.max() >= len(r)):
        bad = idx[(idx < 0) | (idx >= len(r))].flat[0]
        raise ValueError(f"matched holds index {bad}, outside [0, {len(r)}) reference positions")
    gathered = r[idx]  # (n_query, [k,] d)
    qb = q if idx.ndim == 1 else q[:, None, :]
    return _within(_distance(qb, gathered, kind, circular), tol, kind)


def has_true_match(
    query_positions,
    ref_positions,
    *,
    tolerance: float,
    kind: str,
    circular: bool = False,
    work_size: int = _DEFAULT_WORK,
) -> np.ndarray:
    """Whether each query has at least one reference within ``tolerance``.

    This is the denominator of the alternative Recall ("queries with at least
    one true match"); it uses the same distance and the same edge rule as
    :func:`match_is_correct`, so ``match_is_correct(...)`` True implies
    ``has_true_match(...)`` True.

    Algorithm (memory ``O(n_query + n_ref)`` plus ``work_size`` pairs):

    * 1-D kinds (percent, frame, and metres with ``d = 1``): the references
      are sorted once; for each query the nearest reference on either side
      (cyclically for ``circular``) is found by binary search and its
      distance tested -- ``O((n_query + n_ref) log n_ref)``.
    * metres with ``d >= 2`` and latlon: the references are sorted along one
      axis (the coordinate of largest spread; for latlon a coordinate of the
      points on the sphere, with a conservative chord bound); the references
      inside each query's band along that axis are screened with a cheap
      squared (chord) distance and confirmed with the exact distance, at most
      ``work_size`` pairs at a time; the 32 references nearest along the axis
      are tried first, so only queries without a nearby match scan their whole
      band. The cost is then about ``n_query x 32`` plus the band sizes of the
      unmatched queries (at worst ``n_query x n_ref`` when the route runs
      along one axis with no match).

    Args:
      query_positions: ``(n_query,)`` or ``(n_query, d)``.
      ref_positions: ``(n_ref,)`` or ``(n_ref, d)``.
      tolerance: as :func:`match_is_correct`.
      kind: one of :data:`GROUND_TRUTH_KINDS`.
      circular: percent only -- loop route.
      work_size: the most (query, reference) pairs examined at once (>= 1).

    Returns:
      bool ``(n_query,)``.

    Raises:
      ValueError: as :func:`match_is_correct`; ``work_size < 1``.
    """
    kind = _check_kind(kind, circular)
    tol = check_number("tolerance", tolerance, minimum=0)
    q, r = _check_pair(query_positions, ref_positions, kind)
    check_positive("work_size", work_size)
    if q.shape[1] == 1 and kind != "latlon":
        return _has_match_1d(q, r, tol, kind, circular)
    return _has_match_band(q, r, tol, kind, int(work_size))


def _has_match_1d(q, r, tol, kind, circular) -> np.ndarray:
    qv = q[:, 0]
    rv = np.sort(r[:, 0])
    if circular:
        qv = np.mod(qv, _PERIOD_PERCENT)
        rv = np.sort(np.mod(rv, _PERIOD_PERCENT))
    n = len(rv)
    right = np.searchsorted(rv, qv, side="left")
    if circular:
        cand = (rv[(right - 1) % n], rv[right % n])
    else:
        cand = (rv[np.clip(right - 1, 0, n - 1)], rv[np.clip(right, 0, n - 1)])
    out = np.zeros(len(qv), dtype=bool)
    for c in cand:
        out |= _within(_distance(q, c[:, None], kind, circular), tol, kind)
    return out


def _has_match_band(q, r, tol, kind, work_size) -> np.ndarray:
    if kind == "latlon":
        # Points on the sphere: the great-circle distance d and the chord c
        # satisfy c = 2R sin(d / 2R) <= d, and each Cartesian coordinate
        # differs by at most c. So coordinate differences <= tol bound the search.
        def xyz(p):
            lat, lon = np.radians(p[:, 0]), np.radians(p[:, 1])
            return EARTH_RADIUS_M * np.stack(
                [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=1
            )

        qa, ra = xyz(q), xyz(r)
        screen_tol = 2 * EARTH_RADIUS_M * np.sin(min(tol / (2 * EARTH_RADIUS_M), np.pi / 2))
    else:
        qa, ra = q, r
        screen_tol = tol
    # Conservative screen: never rejects a pair that the exact test accepts.
    bound = screen_tol * (1.0 + 1e-6) + 1e-6
    axis = int(np.argmax(np.ptp(ra, axis=0)))
    order = np.argsort(ra[:, axis], kind="stable")
    r_sorted, ra_sorted = r[order], ra[order]
    key = ra_sorted[:, axis]
    lo = np.searchsorted(key, qa[:, axis] - bound, side="left")
    hi = np.searchsorted(key, qa[:, axis] + bound, side="right")
    out = np.zeros(len(q), dtype=bool)

    def test_pairs(qidx, ridx):
        near = np.sum((qa[qidx] - ra_sorted[ridx]) ** 2, axis=1) <= bound * bound
        qidx, ridx = qidx[near], ridx[near]
        ok = _within(_distance(q[qidx], r_sorted[ridx], kind, False), tol, kind)
        out[qidx[ok]] = True

    # Pass 1 (cheap): the references nearest along the sort axis, where a
    # route's true match usually is.
    centre = np.searchsorted(key, qa[:, axis])
    k = 16
    for off in range(-k, k):
        ridx = centre + off
        valid = (ridx >= lo) & (ridx < hi)
        test_pairs(np.flatnonzero(valid), ridx[valid])
    # Pass 2 (exact): the whole band of the queries still without a match.
    todo = np.flatnonzero(~out & (hi > lo))
    counts = hi - lo
    start = 0
    while start < len(todo):
        # Take queries until their bands reach work_size pairs (at least one query).
        csum = np.cumsum(counts[todo[start:]])
        stop = start + max(1, int(np.searchsorted(csum, work_size, side="right")))
        block = todo[start:stop]
        if len(block) == 1 and counts[block[0]] > work_size:
            qi = block[0]
            for s in range(lo[qi], hi[qi], work_size):
                ridx = np.arange(s, min(s + work_size, hi[qi]))
                test_pairs(np.full(len(ridx), qi), ridx)
                if out[qi]:
                    break
        else:
            c = counts[block]
            qidx = np.repeat(block, c)
            offsets = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
            test_pairs(qidx, np.repeat(lo[block], c) + offsets)
        start = stop
    return out


def chance_recall_at_1(
    query_positions,
    ref_positions,
    *,
    tolerance: float,
    kind: str,
    circular: bool = False,
    work_size: int = _DEFAULT_WORK,
) -> float:
    """Recall@1 of a uniformly random answer: the mean fraction of references within tolerance.

    ``mean over queries q of #{r : distance(q, r) <= tolerance} / n_ref``, with the
    distance and edge rule of :func:`match_is_correct` (so it is the expected
    Recall@1, all-queries denominator, of a method that answers a uniformly
    random reference). 1-D kinds sort the references once,
    ``O((n_query + n_ref) log n_ref)``; the others test ``work_size`` (query,
    reference) pairs at a time, ``O(n_query x n_ref)`` time, bounded memory.

    Args:
      query_positions, ref_positions, tolerance, kind, circular: as
        :func:`match_is_correct`.
      work_size: the most pairs examined at once (>= 1).

    Returns:
      float in ``[0, 1]``.
    """
    kind = _check_kind(kind, circular)
    tol = check_number("tolerance", tolerance, minimum=0)
    q, r = _check_pair(query_positions, ref_positions, kind)
    check_positive("work_size", work_size)
    n_ref = len(r)
    if q.shape[1] == 1 and kind != "latlon":
        rv = np.sort(r[:, 0])
        bound = tol if kind == "frame" else tol * (1.0 + RELATIVE_SLACK)
        if circular:
            rv = np.sort(np.mod(rv, _PERIOD_PERCENT))
            ext = np.concatenate([rv - _PERIOD_PERCENT, rv, rv + _PERIOD_PERCENT])
            qv = np.mod(q[:, 0], _PERIOD_PERCENT)
            lo = np.searchsorted(ext, qv - bound, side="left")
            hi = np.searchsorted(ext, qv + bound, side="right")
            counts = np.minimum(hi - lo, n_ref)
        else:
            lo = np.searchsorted(rv, q[:, 0] - bound, side="left")
            hi = np.searchsorted(rv, q[:, 0] + bound, side="right")
            counts = hi - lo
        return float(np.mean(counts) / n_ref)
    total = 0
    per = max(1, work_size // max(1, len(q)))
    for s in range(0, n_ref, per):
        block = r[s : s + per]
        d = _distance(q[:, None, :], block[None, :, :], kind, circular)
        total += int(np.count_nonzero(_within(d, tol, kind)))
    return float(total / (len(q) * n_ref))
