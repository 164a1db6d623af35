"""Exact references and checks of the peers (numpy, FAISS), and the host block merge."""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from ..search.ranking import host_merge_best
from .workload import KEY_SHIFT, DisagreementError, popcounts

# --------------------------------------------------------------------------- exact reference


def numpy_overlaps(queries: np.ndarray, refs: np.ndarray, *, chunk: int = 65536) -> np.ndarray:
    """``S[query, ref] = popcount(Q AND R)``, int32 ``(n_query, n_ref)`` (numpy, chunked)."""
    out = np.empty((queries.shape[0], refs.shape[0]), np.int32)
    for i, q in enumerate(queries):
        for lo in range(0, refs.shape[0], chunk):
            part = np.bitwise_count(np.bitwise_and(refs[lo : lo + chunk], q))
            out[i, lo : lo + chunk] = part.sum(axis=1, dtype=np.int32)
    return out


def reference_match(overlaps: np.ndarray, q_pop, r_pop, *, rac: bool) -> np.ndarray:
    """The obviously-correct best reference per query: int64 ``(n_query,)``.

    Without RAC the ranking is that of ``S``; with RAC that of the fraction
    ``S / max(|R|, |Q|, 1)``, compared exactly with :class:`~fractions.Fraction`
    among the float64 candidates (every exact maximiser has the maximal
    correctly-rounded float64 key). Ties go to the lowest index.
    """
    overlaps = np.asarray(overlaps, np.int64)
    r_pop = np.asarray(r_pop, np.int64)
    best = np.empty(overlaps.shape[0], np.int64)
    for i, s in enumerate(overlaps):
        if not rac:
            best[i] = int(np.argmax(s))  # first maximum = lowest index
            continue
        m = np.maximum(np.maximum(r_pop, int(q_pop[i])), 1)
        key = s / m
        k_max = key.max()
        if k_max == 0:
            best[i] = 0
            continue
        cand = np.flatnonzero(key >= k_max * (1 - 1e-9))
        values = [Fraction(int(s[c]), int(m[c])) for c in cand]
        best[i] = int(cand[values.index(max(values))])  # index(): the first = lowest
    return best


def _rac_key(s: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``floor(S * 2**26 / M)``: ranks ``S / M`` exactly for ``S <= M <= 2**13`` (int64)."""
    # distinct fractions S/M <= 1 with M <= 2**13 differ by >= 1 / (M1 M2) >= 2**-26
    return (s.astype(np.int64) << (2 * KEY_SHIFT)) // m


def numpy_match(queries: np.ndarray, refs: np.ndarray, r_pop=None, *, chunk: int = 65536):
    """The numpy peer: Flash RAC top-1 per query, int64 ``(n_query,)`` (ties -> lowest)."""
    r_pop = popcounts(refs) if r_pop is None else r_pop
    q_pop = popcounts(queries)
    out = np.empty(queries.shape[0], np.int64)
    s = np.empty(refs.shape[0], np.int64)
    for i, q in enumerate(queries):
        for lo in range(0, refs.shape[0], chunk):
            part = np.bitwise_count(np.bitwise_and(refs[lo : lo + chunk], q))
            s[lo : lo + chunk] = part.sum(axis=1, dtype=np.int64)
        m = np.maximum(np.maximum(r_pop, q_pop[i]), 1)
        out[i] = int(np.argmax(_rac_key(s, m)))
    return out


def check_indices(method: str, got, expected, *, what: str = "") -> None:
    """Raise :class:`DisagreementError` unless ``got`` equals ``expected`` exactly.

    Args:
      method: the peer's name (for the message).
      got: its indices ``(n_query,)``.
      expected: the reference indices, same shape.
      what: the workload (for the message).
    """
    got = np.asarray(got).astype(np.int64).ravel()
    expected = np.asarray(expected).astype(np.int64).ravel()
    if got.shape != expected.shape:
        raise DisagreementError(
            f"{method} {what}: {got.shape[0]} indices, the reference has {expected.shape[0]}"
        )
    bad = np.flatnonzero(got != expected)
    if bad.size:
        q = int(bad[0])
        raise DisagreementError(
            f"{method} {what}: {bad.size} of {got.size} queries disagree with the reference; "
            f"first: query {q} -> {int(got[q])}, expected {int(expected[q])}"
        )


def faiss_hammings(queries: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """Hamming distances ``(n_query, n_ref)`` int32 from ``faiss.hammings``."""
    import faiss

    q = np.ascontiguousarray(queries).view(np.uint8)
    r = np.ascontiguousarray(refs).view(np.uint8)
    dis = np.empty((q.shape[0], r.shape[0]), np.int32)
    faiss.hammings(
        faiss.swig_ptr(q), faiss.swig_ptr(r), q.shape[0], r.shape[0], q.shape[1],
        faiss.swig_ptr(dis),
    )  # fmt: skip
    return dis


def check_faiss(
    hamming, overlaps, q_pop, r_pop, *, flash_plain, flash_rac, knn_distances, what: str = ""
) -> None:
    """Check that FAISS's Hamming distances give exactly Flash's overlaps and indices.

    Args:
      hamming: FAISS Hamming matrix ``(n_query, n_ref)`` of a query subset.
      overlaps: numpy ``S`` of the same subset.
      q_pop, r_pop: popcounts of the queries and the references.
      flash_plain: ``flash_match(rac=False)`` indices of the subset.
      flash_rac: ``flash_match(rac=True)`` indices of the subset.
      knn_distances: the distances FAISS ``search(k=1)`` returned for the subset.
      what: the workload (for messages).

    Raises:
      DisagreementError: on any mismatch.
    """
    hamming = np.asarray(hamming, np.int64)
    twice = np.asarray(q_pop, np.int64)[:, None] + np.asarray(r_pop, np.int64)[None, :] - hamming
    if np.any(twice % 2) or not np.array_equal(twice // 2, overlaps):
        raise DisagreementError(f"faiss {what}: (|Q| + |R| - hamming) / 2 != popcount(Q AND R)")
    s = twice // 2
    check_indices("faiss argmax S", reference_match(s, q_pop, r_pop, rac=False), flash_plain,
                  what=what)  # fmt: skip
    check_indices("faiss argmax S_w", reference_match(s, q_pop, r_pop, rac=True), flash_rac,
                  what=what)  # fmt: skip
    knn = np.asarray(knn_distances, np.int64).ravel()
    if not np.array_equal(knn, hamming.min(axis=1)):
        raise DisagreementError(f"faiss {what}: search(k=1) is not at the minimum Hamming distance")


def merge_best(best, block_idx, block_s, block_m, offset: int):
    """Merge a block's winners into the running best ``(idx, s, m)`` exactly.

    ``s / m`` is compared by integer cross-multiplication; on equal scores the
    running best (an earlier block, so a lower index) is kept.
    """
    new = (block_s, block_m, np.asarray(block_idx, np.int64) + offset)
    old = None if best is None else (best[1], best[2], best[0])
    s, m, idx = host_merge_best(old, new)
    return idx, s, m


def winner_scores(queries, refs, idx, *, rac: bool = True):
    """``(S, M)`` of each query against its winner ``refs[idx]`` (M = 1 without RAC)."""
    r = refs[np.asarray(idx, np.int64)]
    s = np.bitwise_count(queries & r).sum(axis=1, dtype=np.int64)
    if not rac:
        return s, np.ones_like(s)
    m = np.maximum(np.maximum(popcounts(r), popcounts(queries)), 1)
    return s, m
