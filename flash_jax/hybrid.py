"""Both layouts of one database, and the rule that picks one per query batch.

The dense kernel (:func:`flash_jax.flash_match`) reads every reference's 175
words once per query batch; the transposed index
(:func:`flash_jax.transposed_match`) reads only the bit-rows of each query's
active pixels, once per query. Sparse, small batches (sub-millisecond windows,
online localisation) are much faster transposed; dense or large batches
(offline evaluation) on the dense kernel, whose queries-in-lanes layout shares
each database load among 16 queries. Both return identical indices and scores
(tested), so the choice is only about speed.

The rule (:func:`prefer_transposed`) is a cost model fitted to
``experiments/transposed_vs_dense.py`` on the 2-core development CPU (N =
1.3x10^6, results committed under ``experiments/results/transposed/``). Both
layouts cost time linear in N, so the model is in milliseconds per 10^6
references, with ``rows`` = a query's active pixels padded to its bucket (15,
30, 45, 60, 90, 120, 180, 240, 480, 960, ...):

* transposed, per query: a single query ``0.35 + 0.0095 rows`` (``1.5 +
  0.0154 rows`` above 240 rows); in a batch ``0.1 + 0.0107 rows`` (``1.55 +
  0.0159 rows`` above 240: the device filters the next queries while the
  host ranks the current one);
* dense, per batch of ``B``: ``32 B`` for ``B < 8`` (one pass per query),
  ``97 + 6.0 B`` from 8 on (the queries-in-lanes layout).

The transposed index is used when its summed cost is lower. In the measured
grid it wins for every single query up to 500 active pixels (18 ms vs 43 ms
at k = 500), in batches of 16 up to ~300 active pixels per query and in
batches of 64 up to ~170 (64 queries of 27 pixels: 33 ms vs 0.62 s); the
committed table shows the rule's pick next to the measured winner (the same
in all 32 cases). On another machine rerun the experiment and pass
``layout=`` explicitly if the crossover moved.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ._chunks import check_positive
from .search import _LANES_FROM, PreparedRefs, _check_packed, flash_match, prepare_refs
from .transposed import TransposedIndex, build_transposed_index, transposed_match
from .transposed_kernels import _BYTE_GROUPS, _NIBBLE_ROWS, _bucket

__all__ = ["HybridIndex", "prefer_transposed"]

# cost model, milliseconds per 10^6 references (fitted, see the module docstring)
_SINGLE = ((0.35, 0.0095), (1.5, 0.0154))  # (a, b): a + b rows, up to / above 240 rows
_BATCHED = ((0.1, 0.0107), (1.55, 0.0159))
_DENSE_PER_QUERY = 32.0  # B < 8
_DENSE_BATCH = (97.0, 6.0)  # B >= 8: a + b B
_BYTE_ROWS = _BYTE_GROUPS * _NIBBLE_ROWS  # 240: above it the transposed count is int32
LAYOUTS = ("auto", "dense", "transposed")
DECISION_BATCH = 64  # queries per layout decision in match(layout="auto")


def _dense_cost(n_queries: int) -> float:
    if n_queries < _LANES_FROM:
        return _DENSE_PER_QUERY * n_queries
    return _DENSE_BATCH[0] + _DENSE_BATCH[1] * n_queries


def _transposed_cost(n_queries: int, rows: int) -> float:
    """One query's cost in a batch of ``n_queries`` (ms per 10^6 references)."""
    a, b = (_SINGLE if n_queries == 1 else _BATCHED)[rows > _BYTE_ROWS]
    return a + b * rows


def prefer_transposed(n_queries: int, active_pixels) -> bool:
    """Whether the transposed index is expected to be faster for this query batch.

    Args:
      n_queries: queries in the batch.
      active_pixels: active pixels per query: an int (every query) or a
        sequence of ``n_queries`` ints.

    Returns:
      True when the cost model of the module docstring prefers the transposed
      index (ties go to the dense kernel).
    """
    n_queries = check_positive("n_queries", n_queries)
    ks = np.asarray(active_pixels)
    if ks.dtype == bool or not np.issubdtype(ks.dtype, np.integer):
        raise TypeError(f"active_pixels must be integers, got dtype {ks.dtype}")
    if ks.ndim == 0:
        ks = np.full(n_queries, ks)
    elif ks.shape != (n_queries,):
        raise ValueError(
            f"active_pixels must be one int or {n_queries} ints (one per query), "
            f"got shape {ks.shape}"
        )
    if np.any(ks < 0):
        raise ValueError("active_pixels must be >= 0")
    cost = sum(_transposed_cost(n_queries, _bucket(int(k))) for k in ks)
    return bool(cost < _dense_cost(n_queries))


@dataclass(frozen=True)
class HybridIndex:
    """One reference database in both layouts; :meth:`match` picks one per query batch.

    Memory: both layouts, i.e. about twice the packed database (each is about
    its size), plus 6 bytes per reference.

    Attributes:
      dense: the :class:`flash_jax.PreparedRefs` of :func:`flash_jax.flash_match`.
      transposed: the :class:`flash_jax.TransposedIndex`.
    """

    dense: PreparedRefs
    transposed: TransposedIndex

    def __post_init__(self):
        if not isinstance(self.dense, PreparedRefs):
            raise TypeError(f"dense must be a PreparedRefs, got {type(self.dense).__name__}")
        if not isinstance(self.transposed, TransposedIndex):
            raise TypeError(
                f"transposed must be a TransposedIndex, got {type(self.transposed).__name__}"
            )
        mine = (self.dense.n_refs, self.dense.n_words)
        theirs = (self.transposed.n_refs, self.transposed.n_words)
        if mine != theirs:
            raise ValueError(
                f"the two layouts hold different databases: dense {mine[0]} references of "
                f"{mine[1]} words, transposed {theirs[0]} of {theirs[1]}"
            )

    @classmethod
    def build(cls, packed_refs, *, frame_size=None, ref_chunk: int = 512) -> HybridIndex:
        """Both layouts of ``packed_refs`` (uint32 ``(n_ref, n_words)``).

        Args:
          packed_refs: packed reference frames (see :func:`flash_jax.pack_frames`).
          frame_size: optional ``(width, height)``, as for
            :func:`flash_jax.build_transposed_index`.
          ref_chunk: the dense kernel's scan chunk (:func:`flash_jax.prepare_refs`).
        """
        refs = np.asarray(_check_packed("packed_refs", packed_refs))
        transposed = build_transposed_index(refs, frame_size=frame_size)
        return cls(dense=prepare_refs(refs, ref_chunk=ref_chunk), transposed=transposed)

    @property
    def n_refs(self) -> int:
        return self.dense.n_refs

    def match(
        self,
        queries,
        *,
        rac: bool = True,
        top_k: int | None = None,
        query_batch: int = DECISION_BATCH,
        layout: str = "auto",
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference for every query; same results as :func:`flash_jax.flash_match`.

        Args:
          queries: uint32 ``(n_query, n_words)`` packed query frames.
          rac: apply Reference Activity Compensation.
          top_k: None, or the number of best matches: ``layout="auto"`` then
            uses the dense kernel (the rule is fitted to the single best
            match), ``"transposed"`` the transposed index's host ranking (an
            index on CPU).
          query_batch: queries per decision (and per kernel call).
          layout: ``"auto"`` (:func:`prefer_transposed` per batch),
            ``"dense"`` or ``"transposed"``.

        Returns:
          ``(indices, scores)`` as :func:`flash_jax.flash_match` returns them.

        Raises:
          TypeError / ValueError: as the kernels raise them; ValueError for an
          unknown ``layout`` or a bad ``query_batch``.
        """
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        query_batch = check_positive("query_batch", query_batch)
        queries = np.asarray(_check_packed("queries", queries))
        dense = lambda q: flash_match(q, self.dense, rac=rac, top_k=top_k, query_batch=query_batch)  # noqa: E731
        if layout == "dense" or top_k is not None and layout == "auto":
            return dense(queries)
        trans = lambda q: transposed_match(q, self.transposed, rac=rac, top_k=top_k)  # noqa: E731
        if layout == "transposed":
            return trans(queries)
        if queries.shape[1] != self.dense.n_words:  # the kernels' own message
            return dense(queries)
        active = np.bitwise_count(queries).sum(axis=1)
        indices, scores = [], []
        for start in range(0, max(len(queries), 1), query_batch):
            block = queries[start : start + query_batch]
            if len(block) and prefer_transposed(len(block), active[start : start + len(block)]):
                idx, score = trans(block)
            else:
                idx, score = dense(block)
            indices.append(idx)
            scores.append(score)
        if len(indices) == 1:
            return indices[0], scores[0]
        return jnp.concatenate(indices), jnp.concatenate(scores)
