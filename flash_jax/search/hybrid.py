"""Both layouts of one database, and a per-batch choice between them.

The dense kernel (:class:`flash_jax.search.DenseIndex`) reads every
reference's words once per query batch; the transposed index
(:class:`flash_jax.search.TransposedIndex`) reads only the bit-rows of each
query's active pixels, once per query. Sparse, small batches (sub-millisecond
windows, online localisation) are much faster transposed; dense or large
batches (offline evaluation) on the dense kernel, whose queries-in-lanes
layout shares each database load among 16 queries. Both return identical
indices and scores, so the choice (:mod:`flash_jax.search.choice`, a cost
model measured on the machine at hand, about a second or less once per
process and backend) is only about speed.

Memory: both layouts, about twice the packed database, plus 14 bytes per
reference (4 dense and 6 transposed on the device, 4 on the host). With less
memory, use one layout alone (``DenseIndex`` or ``TransposedIndex``, same
``build``/``search`` interface).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .checks import (
    check_flag,
    check_frame_size,
    check_packed,
    check_positive,
    check_same_words,
    check_top_k,
)
from .choice import CostModel, measured_model
from .dense import DenseIndex, prepare_refs
from .transposed import TransposedIndex, build_transposed_index

__all__ = ["DECISION_BATCH", "LAYOUTS", "HybridIndex"]

LAYOUTS = ("auto", "dense", "transposed")  #: the ``layout`` values of :meth:`HybridIndex.search`
DECISION_BATCH = 64  #: queries per layout decision in ``search(layout="auto")``


@dataclass(frozen=True)
class HybridIndex:
    """One reference database in both layouts; :meth:`search` picks one per query batch.

    Attributes:
      dense: the :class:`~flash_jax.search.DenseIndex`.
      transposed: the :class:`~flash_jax.search.TransposedIndex`.
      cost_model: the :class:`~flash_jax.search.CostModel` of the choice;
        None = :func:`~flash_jax.search.measured_model` for this index's
        words per frame (:meth:`model`).
    """

    dense: DenseIndex
    transposed: TransposedIndex
    cost_model: CostModel | None = field(default=None, compare=False)

    def __post_init__(self):
        if not isinstance(self.dense, DenseIndex):
            raise TypeError(
                f"dense must be a DenseIndex (PreparedRefs), got {type(self.dense).__name__}"
            )
        if not isinstance(self.transposed, TransposedIndex):
            raise TypeError(
                f"transposed must be a TransposedIndex, got {type(self.transposed).__name__}"
            )
        if self.cost_model is not None and not isinstance(self.cost_model, CostModel):
            raise TypeError(
                f"cost_model must be a CostModel or None, got {type(self.cost_model).__name__}"
            )
        mine = (self.dense.n_refs, self.dense.n_words)
        theirs = (self.transposed.n_refs, self.transposed.n_words)
        if mine != theirs:
            raise ValueError(
                f"the two layouts hold different databases: dense {mine[0]} references of "
                f"{mine[1]} words, transposed {theirs[0]} of {theirs[1]}"
            )

    @classmethod
    def build(
        cls,
        packed_refs,
        *,
        frame_size=None,
        ref_chunk: int = 512,
        cost_model: CostModel | None = None,
    ) -> HybridIndex:
        """Both layouts of ``packed_refs`` (uint32 ``(n_ref, n_words)``).

        Args:
          packed_refs: packed reference frames (see :func:`flash_jax.pack_frames`).
          frame_size: optional ``(width, height)``, as for
            :meth:`flash_jax.search.DenseIndex.build`.
          ref_chunk: the dense kernel's scan chunk (:func:`flash_jax.prepare_refs`).
          cost_model: as the attribute.

        Memory: the two layouts (each about the packed size) and, during the
        build, one block of each in transit; the input is not copied (a
        numpy array is read in place).
        """
        refs = np.asarray(check_packed("packed_refs", packed_refs))
        transposed = build_transposed_index(refs, frame_size=frame_size)
        dense = prepare_refs(refs, ref_chunk=ref_chunk, frame_size=frame_size)
        return cls(dense=dense, transposed=transposed, cost_model=cost_model)

    @property
    def n_refs(self) -> int:
        return self.dense.n_refs

    @property
    def n_words(self) -> int:
        """Words per packed frame (both layouts agree)."""
        return self.dense.n_words

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """``(width, height)`` when built with one, else None."""
        return self.dense.frame_size

    def model(self) -> CostModel:
        """The cost model of the choice: ``cost_model``, or the measured one.

        Without a given model: :func:`~flash_jax.search.measured_model` for
        ``n_words`` (the backend's rates are measured by small synthetic
        programs on the first call in the process, about a second or less,
        compilation included; nothing of this index is timed or compiled).
        """
        if self.cost_model is not None:
            return self.cost_model
        return measured_model(n_words=self.n_words)

    def search(
        self,
        queries,
        *,
        k: int | None = None,
        rac: bool = True,
        frame_size=None,
        layout: str = "auto",
        query_batch: int = DECISION_BATCH,
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference(s) of every query; identical results in every layout.

        Args:
          queries: uint32 ``(n_query, n_words)`` packed query frames.
          k: None for the best match (``(n_query,)`` results) or the number
            of best matches in rank order (``(n_query, k)``); ``layout="auto"``
            sends top-k to the dense kernel, ``"transposed"`` uses the
            transposed host ranking (an index on CPU).
          rac: apply Reference Activity Compensation.
          frame_size: the queries' ``(width, height)`` when known.
          layout: ``"auto"`` (the cost model per batch of ``query_batch``),
            ``"dense"`` or ``"transposed"``.
          query_batch: queries per decision (and per dense kernel call).

        Returns:
          ``(indices, scores)``: int32 and float32 JAX arrays.

        Raises:
          TypeError / ValueError: as the layouts raise them; ValueError for an
          unknown ``layout`` or a bad ``query_batch``.
        """
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        rac = check_flag("rac", rac)
        query_batch = check_positive("query_batch", query_batch)
        queries = np.asarray(check_packed("queries", queries))
        check_frame_size(frame_size, self.frame_size)
        dense = lambda q: self.dense.search(q, k=k, rac=rac, query_batch=query_batch)  # noqa: E731
        if layout == "dense" or k is not None and layout == "auto":
            return dense(queries)
        # the given model also decides the transposed host-vs-device ranking; None lets
        # that index use its own default (the measured model, when it needs one)
        trans = lambda q: self.transposed.search(q, k=k, rac=rac, cost_model=self.cost_model)  # noqa: E731
        if layout == "transposed":
            return trans(queries)
        if queries.shape[1] != self.dense.n_words or len(queries) == 0:
            return dense(queries)  # the kernels' own message / empty result
        check_top_k(k, self.n_refs)
        model = self.model()
        indices, scores = [], []
        for start, stop, chosen in self.plan(queries, query_batch=query_batch):
            block = queries[start:stop]
            if chosen == "transposed":
                idx, score = self.transposed.search(block, k=k, rac=rac, cost_model=model)
            else:
                idx, score = dense(block)
            indices.append(idx)
            scores.append(score)
        if len(indices) == 1:
            return indices[0], scores[0]
        return jnp.concatenate(indices), jnp.concatenate(scores)

    def plan(self, queries, *, k: int | None = None, query_batch: int = DECISION_BATCH):
        """The layout ``search(layout="auto")`` uses for each batch of packed ``queries``.

        Returns ``[(start, stop, "dense" | "transposed"), ...]`` covering the
        queries in order (top-k and empty batches: the dense layout), decided
        by :meth:`model` per batch of ``query_batch``. The one place of the
        rule, shared by :meth:`search` and the sharded wrapper.

        Raises:
          TypeError / ValueError: queries that are not uint32 ``(n, n_words)``
          frames of this index, a ``query_batch`` below 1.
        """
        queries = np.asarray(check_packed("queries", queries))
        check_same_words(queries.shape[1], self.n_words, "the index has")
        query_batch = check_positive("query_batch", query_batch)
        if (k is not None and k > 1) or len(queries) == 0:
            return [(0, len(queries), "dense")]
        model = self.model()
        active = np.bitwise_count(queries).sum(axis=1)
        out = []
        for start in range(0, len(queries), query_batch):
            stop = min(start + query_batch, len(queries))
            chosen = model.prefer_transposed(stop - start, active[start:stop])
            out.append((start, stop, "transposed" if chosen else "dense"))
        return out

    def match(
        self,
        queries,
        *,
        rac: bool = True,
        top_k: int | None = None,
        query_batch: int = DECISION_BATCH,
        layout: str = "auto",
    ) -> tuple[jax.Array, jax.Array]:
        """The old name of :meth:`search` (``top_k`` = ``k``); kept for existing callers."""
        return self.search(queries, k=top_k, rac=rac, query_batch=query_batch, layout=layout)
