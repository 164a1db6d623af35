"""Precision-recall of single-best-match VPR: the curve, its area, recall at a precision.

Each query's answer is its best match; its **confidence** is that match's
score, oriented so that larger means more confident: the score itself for
similarity methods (Flash's ``S_w``, ``method.higher_is_better`` True) and
the negated distance for distance methods (SAD, Zoom and the sparse-pixel
baselines: a smaller distance is more confident). A threshold on the
confidence accepts the queries at or above it; at each distinct confidence
value ``c`` (from the highest down):

* ``precision(c)`` = correct accepted / accepted;
* ``recall(c)`` = correct accepted / **all queries** (the Recall@1
  denominator of :mod:`flash_jax.metrics`), so the curve ends, with every
  query accepted, at ``recall = Recall@1``.

Queries with equal confidence are accepted together (a threshold cannot
separate them), so the result does not depend on their order.

* ``auc``: area under the curve by steps, ``sum_i (R_i - R_(i-1)) * P_i``
  with ``R_0 = 0`` (the "average precision" sum scaled by Recall@1; 1 only
  for a method that is correct on every query).
* ``recall@100%precision`` / ``recall@99%precision``: the largest recall of a
  threshold whose precision is at least 1 / 0.99 (0 if none).

Memory and time ``O(n log n)`` for ``n`` queries (one sort).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PrecisionRecall", "confidence", "precision_recall", "pr_summary"]


def confidence(best_scores, *, higher_is_better: bool) -> np.ndarray:
    """Best-match scores -> confidences (larger = more confident), float64 ``(n,)``.

    Args:
      best_scores: the best match's score per query (``scores[:, 0]`` of
        ``method.match``), ``(n,)``.
      higher_is_better: the method's orientation (``method.higher_is_better``).
    """
    s = np.asarray(best_scores, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(s)):
        raise ValueError("best_scores holds NaN or inf")
    return s if higher_is_better else -s


class PrecisionRecall:
    """A precision-recall curve: ``recall``, ``precision`` and ``threshold`` (float64 ``(m,)``).

    Points in order of decreasing threshold (increasing recall); ``threshold``
    is the confidence at or above which queries are accepted.
    """

    def __init__(self, recall: np.ndarray, precision: np.ndarray, threshold: np.ndarray):
        self.recall = recall
        self.precision = precision
        self.threshold = threshold

    def auc(self) -> float:
        """Area under the curve by steps: ``sum_i (R_i - R_(i-1)) * P_i``, ``R_0 = 0``."""
        widths = np.diff(np.concatenate([[0.0], self.recall]))
        return float(np.sum(widths * self.precision))

    def recall_at_precision(self, precision: float) -> float:
        """The largest recall of a threshold with precision ``>= precision`` (0 if none)."""
        if not 0 < precision <= 1:
            raise ValueError(f"precision must be in (0, 1], got {precision!r}")
        ok = self.precision >= precision * (1 - 1e-12)
        return float(self.recall[ok].max()) if ok.any() else 0.0


def precision_recall(correct, conf) -> PrecisionRecall:
    """The precision-recall curve of top-1 answers (module docstring).

    Args:
      correct: bool ``(n,)``, whether each query's best match is correct.
      conf: float ``(n,)`` confidences (:func:`confidence`).

    Returns:
      A :class:`PrecisionRecall` with one point per distinct confidence.

    Raises:
      ValueError: empty input or mismatched lengths. TypeError: not bool.
    """
    c = np.asarray(correct)
    if c.dtype != bool or c.ndim != 1:
        raise TypeError(f"correct must be a 1-D bool array, got {c.dtype} {c.shape}")
    v = np.asarray(conf, dtype=np.float64).reshape(-1)
    if len(c) == 0 or len(v) != len(c):
        raise ValueError(f"need as many confidences as queries (> 0), got {len(v)} and {len(c)}")
    if not np.all(np.isfinite(v)):
        raise ValueError("confidences hold NaN or inf")
    order = np.argsort(-v, kind="stable")
    vs, cs = v[order], c[order]
    tp = np.cumsum(cs)
    last = np.flatnonzero(np.concatenate([vs[1:] != vs[:-1], [True]]))  # end of each tie group
    accepted = last + 1
    return PrecisionRecall(
        recall=tp[last] / len(c), precision=tp[last] / accepted, threshold=vs[last]
    )


def pr_summary(correct, conf) -> dict[str, float]:
    """``{"pr_auc", "recall@100%precision", "recall@99%precision"}`` of :func:`precision_recall`."""
    curve = precision_recall(correct, conf)
    return {
        "pr_auc": curve.auc(),
        "recall@100%precision": curve.recall_at_precision(1.0),
        "recall@99%precision": curve.recall_at_precision(0.99),
    }
