"""Tests of flash_jax/sequence.py against a hand-worked case and a numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

from flash_jax.sequence import sequence_match, sequence_scores, velocity_offsets


def _reference(rows, offsets, higher):
    """Sequential float64 sums in numpy, candidate by candidate."""
    m, n = rows.shape
    worst = -np.inf if higher else np.inf
    best = np.full(n, worst)
    for off in offsets:
        for r in range(n):
            if any(r - off[i] < 0 for i in range(m)):
                continue
            total = 0.0
            for i in range(m):
                total += rows[i, r - off[i]]
            best[r] = max(best[r], total) if higher else min(best[r], total)
    return best


def test_velocity_offsets_round_half_up_exactly():
    np.testing.assert_array_equal(
        velocity_offsets(4, [0.5, 1, 1.5]), [[0, 1, 1, 2], [0, 1, 2, 3], [0, 2, 3, 5]]
    )
    np.testing.assert_array_equal(velocity_offsets(3, [1], step=2), [[0, 2, 4]])
    with pytest.raises(ValueError, match="length"):
        velocity_offsets(0, [1])
    with pytest.raises(ValueError, match="velocities"):
        velocity_offsets(2, [-1])


def test_hand_worked_case():
    # 3 references, sequence of 2 queries, v = 1: r's score = s(q_t, r) + s(q_t-1, r - 1)
    rows = np.array([[1.0, 5.0, 2.0], [4.0, 0.0, 3.0]])  # rows[0] = latest query
    got = sequence_scores(rows, velocity_offsets(2, [1]), higher_is_better=True)
    # r=0 has no predecessor (off-route: -inf); r=1: 5 + 4 = 9; r=2: 2 + 0 = 2
    np.testing.assert_array_equal(got, [-np.inf, 9.0, 2.0])
    # v = 0 (a stop) and v = 1 together: best of both per reference
    got = sequence_scores(rows, velocity_offsets(2, [0, 1]), higher_is_better=True)
    np.testing.assert_array_equal(got, [5.0, 9.0, 5.0])
    # distances: the minimum
    got = sequence_scores(rows, velocity_offsets(2, [0, 1]), higher_is_better=False)
    np.testing.assert_array_equal(got, [5.0, 5.0, 2.0])


@pytest.mark.parametrize("higher", [True, False])
@pytest.mark.parametrize("seed", range(4))
def test_equals_numpy_reference(seed, higher):
    rng = np.random.default_rng(seed)
    n, length = 40, int(rng.integers(1, 6))
    offsets = velocity_offsets(length, [0.5, 0.75, 1.0, 1.5], step=int(rng.integers(1, 3)))
    for m in range(1, length + 1):
        rows = rng.random((m, n)) * 100
        if seed % 2:
            rows = np.round(rows)  # integer scores: many ties
        got = sequence_scores(rows, offsets, higher_is_better=higher)
        np.testing.assert_array_equal(got, _reference(rows, offsets, higher))


def test_sequence_match_streams_rows_and_ranks_with_ties_to_lowest():
    rng = np.random.default_rng(7)
    n_q, n = 12, 30
    scores = np.round(rng.random((n_q, n)) * 5)  # integer: ties
    positions = np.array([0, 1, 2, 3, 6, 7, 8, 9, 10, 11, 12, 13])
    calls = []

    def rows(j):
        calls.append(len(j))
        return scores[j]

    known, idx, sc = sequence_match(
        rows, positions, length=3, higher_is_better=True, velocities=[1], k=4, batch=5
    )
    assert max(calls) <= 5 and sum(calls) == n_q
    # known: positions 0..3 (history or traverse start) and 8..13 (6, 7 evaluated before)
    np.testing.assert_array_equal(known, [True] * 4 + [False, False] + [True] * 6)
    offsets = velocity_offsets(3, [1])
    by_pos = dict(zip(positions.tolist(), scores, strict=True))
    k = 0
    for p, ok in zip(positions, known, strict=True):
        if not ok:
            continue
        need = [p - i for i in range(3) if p - i >= 0]
        want = _reference(np.stack([by_pos[q] for q in need]), offsets, True)
        order = np.lexsort((np.arange(n), -want))[:4]  # best first, ties -> lowest index
        np.testing.assert_array_equal(idx[k], order)
        np.testing.assert_array_equal(sc[k], want[order])
        k += 1
    assert k == len(idx)
