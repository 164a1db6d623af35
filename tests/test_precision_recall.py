"""Tests of flash_jax/precision_recall.py: a hand-worked case and a brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flash_jax.precision_recall import confidence, pr_summary, precision_recall


def test_hand_worked_case():
    # confidences 0.9 (T), 0.8 (F), 0.8 (T), 0.5 (T), 0.1 (F); 5 queries
    correct = np.array([True, False, True, True, False])
    conf = np.array([0.9, 0.8, 0.8, 0.5, 0.1])
    curve = precision_recall(correct, conf)
    # thresholds 0.9: 1/1; 0.8 (both 0.8 accepted together): 2/3; 0.5: 3/4; 0.1: 3/5
    np.testing.assert_array_equal(curve.threshold, [0.9, 0.8, 0.5, 0.1])
    np.testing.assert_allclose(curve.precision, [1, 2 / 3, 3 / 4, 3 / 5])
    np.testing.assert_allclose(curve.recall, [1 / 5, 2 / 5, 3 / 5, 3 / 5])
    # AUC by steps: 0.2 * 1 + 0.2 * 2/3 + 0.2 * 3/4 + 0 * 3/5
    assert curve.auc() == pytest.approx(0.2 + 0.2 * 2 / 3 + 0.2 * 0.75)
    s = pr_summary(correct, conf)
    assert s["recall@100%precision"] == pytest.approx(0.2)
    assert s["recall@99%precision"] == pytest.approx(0.2)
    assert precision_recall(correct, conf).recall_at_precision(0.7) == pytest.approx(0.6)


def test_orientation():
    # distances: smaller is more confident
    np.testing.assert_array_equal(confidence([3.0, 1.0], higher_is_better=False), [-3.0, -1.0])
    np.testing.assert_array_equal(confidence([3.0, 1.0], higher_is_better=True), [3.0, 1.0])
    correct = np.array([False, True])
    dist = np.array([3.0, 1.0])
    s = pr_summary(correct, confidence(dist, higher_is_better=False))
    assert s["recall@100%precision"] == 0.5  # the closer match is the correct one
    assert pr_summary(correct, dist)["recall@100%precision"] == 0.0


def _reference(correct, conf):
    """Brute force: every distinct threshold, accept conf >= threshold."""
    n = len(correct)
    pts = []
    for t in sorted(set(conf.tolist()), reverse=True):
        acc = conf >= t
        tp = int(np.count_nonzero(correct & acc))
        pts.append((tp / n, tp / int(acc.sum())))
    r = np.array([p[0] for p in pts])
    p = np.array([p[1] for p in pts])
    auc = float(np.sum(np.diff(np.concatenate([[0.0], r])) * p))
    r100 = max([ri for ri, pi in pts if pi >= 1.0], default=0.0)
    r99 = max([ri for ri, pi in pts if pi >= 0.99], default=0.0)
    return r, p, auc, r100, r99


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.booleans(), st.integers(0, 6)), min_size=1, max_size=60),
)
def test_matches_brute_force(items):
    correct = np.array([c for c, _ in items])
    conf = np.array([float(v) for _, v in items])
    r, p, auc, r100, r99 = _reference(correct, conf)
    curve = precision_recall(correct, conf)
    np.testing.assert_allclose(curve.recall, r)
    np.testing.assert_allclose(curve.precision, p)
    s = pr_summary(correct, conf)
    assert s["pr_auc"] == pytest.approx(auc)
    assert s["recall@100%precision"] == pytest.approx(r100)
    assert s["recall@99%precision"] == pytest.approx(r99)


def test_errors():
    with pytest.raises(TypeError, match="bool"):
        precision_recall(np.array([1, 0]), np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="as many"):
        precision_recall(np.array([True]), np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="NaN"):
        precision_recall(np.array([True]), np.array([np.nan]))
    with pytest.raises(ValueError, match="precision must be"):
        precision_recall(np.array([True]), np.array([1.0])).recall_at_precision(0)
