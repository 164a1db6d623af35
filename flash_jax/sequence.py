"""Sequence matching: an optional post-process of any single-window method.

A query sequence of length ``L`` ends at query ``t`` (queries in traverse
order, consecutive in the evaluated sequence). Its score against reference
``r`` at velocity ratio ``v`` is

    S_seq(t, r, v) = sum over i < L of s(q_(t-i), r - off(v, i)),
    off(v, i) = round_half_up(v * step * i),

with ``s`` the method's own single-window score (Flash's ``S_w``: higher is
better; SAD/Zoom distances: lower is better) and ``step`` the query spacing
in windows (references are windows of the same duration, so ``v = 1`` means
the same speed in both traverses). The score of ``r`` is the best over the
velocity ratios (max for similarities, min for distances); a candidate whose
path leaves the database (``r - off(v, i) < 0``) does not exist for that
``v``, and a reference with no valid path gets the worst score. The answer is
the best reference, ties -> lowest index (as everywhere in flash_jax). For
the first queries of a traverse, the sequence holds only the ``t + 1``
queries that exist (``i <= t``).

Exactness and memory: the sums are float64 (in a ``jax.enable_x64`` scope),
accumulated in the order ``i = 0, 1, ..., L - 1`` (bitwise equal to that
sequential sum in numpy; exact for integer scores: Flash without RAC, SAD,
Zoom without RAC). Per query, only the ``L`` single-window score rows of
its sequence are held (``O(L x N)`` for ``N`` references) plus one ``(V, N)``
accumulator for ``V`` velocities; there is never a query x reference matrix.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np

from .checks import check_positive

__all__ = [
    "DEFAULT_VELOCITIES",
    "sequence_match",
    "sequence_scores",
    "velocity_offsets",
]

#: Velocity ratios (query speed / reference speed) tried by default.
DEFAULT_VELOCITIES: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5)


def velocity_offsets(length: int, velocities: Sequence, *, step: int = 1) -> np.ndarray:
    """Reference offsets ``off(v, i) = round_half_up(v * step * i)``: int64 ``(V, L)``.

    Velocities are read exactly (``Fraction(str(v))`` for floats), so 0.5 x 3
    is 1.5 -> 2, not a float's 1.4999.
    """
    length = check_positive("sequence length", length)
    step = check_positive("step", step)
    vs = [Fraction(str(v)) if isinstance(v, float) else Fraction(v) for v in velocities]
    if not vs or any(v < 0 for v in vs):
        raise ValueError(f"velocities must be a non-empty list of numbers >= 0, got {velocities}")
    return np.array(
        [[int((2 * v * step * i + 1) // 2) for i in range(int(length))] for v in vs],
        dtype=np.int64,
    )


def _accumulate(rows, valid, offsets, worst):
    """``(V, N)`` sums of ``rows[i, r - off[v, i]]`` over valid ``i`` (worst: off-route)."""
    n = rows.shape[1]
    r = jnp.arange(n)

    def body(i, acc):
        total, ok = acc
        src = r[None, :] - offsets[:, i][:, None]  # (V, N)
        inside = src >= 0
        val = rows[i][jnp.clip(src, 0, n - 1)]
        use = valid[i]
        total = jnp.where(use, total + jnp.where(inside, val, 0.0), total)
        ok = jnp.where(use, ok & inside, ok)
        return total, ok

    init = (jnp.zeros(offsets.shape[:1] + (n,), rows.dtype), jnp.ones((offsets.shape[0], n), bool))
    total, ok = jax.lax.fori_loop(0, rows.shape[0], body, init)
    return jnp.where(ok, total, worst)


_accumulate_jit = jax.jit(_accumulate)


def sequence_scores(rows, offsets, *, higher_is_better: bool) -> np.ndarray:
    """Sequence scores of every reference for one query sequence (module docstring).

    Args:
      rows: float ``(m, N)``, ``m <= L``: ``rows[i]`` = the single-window scores
        of query ``t - i`` against all ``N`` references (``rows[0]`` = the
        sequence's last query).
      offsets: int ``(V, L)`` from :func:`velocity_offsets`.
      higher_is_better: the method's orientation.

    Returns:
      float64 ``(N,)``: the best over velocities; ``-inf`` (similarities) or
      ``+inf`` (distances) for references without a path inside the database.
    """
    rows = np.asarray(rows, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    if rows.ndim != 2 or offsets.ndim != 2 or rows.shape[0] > offsets.shape[1] or not rows.size:
        raise ValueError(
            f"rows must be (m, N) with 1 <= m <= L and offsets (V, L), got {rows.shape} "
            f"and {offsets.shape}"
        )
    length = offsets.shape[1]
    padded = np.zeros((length, rows.shape[1]))
    padded[: rows.shape[0]] = rows
    valid = np.arange(length) < rows.shape[0]
    worst = -np.inf if higher_is_better else np.inf
    with jax.enable_x64(True):
        per_v = np.asarray(
            _accumulate_jit(
                jnp.asarray(padded), jnp.asarray(valid), jnp.asarray(offsets), jnp.float64(worst)
            )
        )
    return per_v.max(axis=0) if higher_is_better else per_v.min(axis=0)


def sequence_match(
    score_rows: Callable[[np.ndarray], np.ndarray],
    positions,
    *,
    length: int,
    higher_is_better: bool,
    velocities: Sequence = DEFAULT_VELOCITIES,
    step: int = 1,
    k: int = 1,
    batch: int = 16,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sequence-matched answers of every evaluated window whose sequence is known.

    Args:
      score_rows: ``score_rows(j) -> float (len(j), N)``: the single-window
        scores of evaluated windows ``j`` (int indices into ``positions``)
        against all references, e.g. :func:`flash_jax.flash_scores` rows.
        Called in traverse order on at most ``batch`` windows at a time.
      positions: int ``(n,)`` strictly increasing positions of the evaluated
        windows in the query sequence (0 = its first window).
      length: the sequence length ``L`` (1 = the single-window answers).
      higher_is_better: the method's orientation.
      velocities: velocity ratios (:data:`DEFAULT_VELOCITIES`).
      step: query spacing in reference windows.
      k: answers per query, best first.
      batch: windows whose rows are computed per call.

    Returns:
      ``(known, indices, scores)``: bool ``(n,)`` -- the windows whose ``L - 1``
      predecessors were all evaluated (or that are within ``L - 1`` of the
      sequence start); int64 ``(n_known, k)`` answers and float64
      ``(n_known, k)`` sequence scores of those windows, best first.
      Memory ``O((L + batch) x N)``.
    """
    pos = np.asarray(positions, dtype=np.int64)
    if pos.ndim != 1 or pos.size == 0 or np.any(np.diff(pos) <= 0) or pos[0] < 0:
        raise ValueError("positions must be a non-empty, strictly increasing array >= 0")
    offsets = velocity_offsets(length, velocities, step=step)
    batch = max(1, int(batch))
    buffer: dict[int, np.ndarray] = {}  # position -> score row, the last L positions
    known = np.zeros(len(pos), bool)
    out_idx, out_score = [], []
    for start in range(0, len(pos), batch):
        j = np.arange(start, min(start + batch, len(pos)))
        rows = np.asarray(score_rows(j), dtype=np.float64)
        if rows.ndim != 2 or rows.shape[0] != len(j):
            raise ValueError(f"score_rows returned shape {rows.shape} for {len(j)} windows")
        for w, row in zip(j, rows, strict=True):
            p = int(pos[w])
            buffer[p] = row
            for old in [q for q in buffer if q <= p - length]:
                del buffer[old]
            need = [p - i for i in range(length) if p - i >= 0]
            if any(q not in buffer for q in need):
                continue
            known[w] = True
            seq = sequence_scores(
                np.stack([buffer[q] for q in need]), offsets, higher_is_better=higher_is_better
            )
            key = seq if higher_is_better else -seq
            order = np.argsort(-key, kind="stable")[:k]
            out_idx.append(order)
            out_score.append(seq[order])
    if not out_idx:
        return known, np.zeros((0, k), np.int64), np.zeros((0, k))
    return known, np.asarray(out_idx, dtype=np.int64), np.asarray(out_score, dtype=np.float64)
