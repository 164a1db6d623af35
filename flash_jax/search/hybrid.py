"""Both layouts of one database, and a per-batch choice between them.

The dense kernel (:class:`flash_jax.search.DenseIndex`) reads every
reference's words once per query batch; the transposed index
(:class:`flash_jax.search.TransposedIndex`) reads only the bit-rows of each
query's active pixels, once per query. Sparse, small batches (sub-millisecond
windows, online localisation) are much faster transposed; dense or large
batches (offline evaluation) on the dense kernel, whose queries-in-lanes
layout shares each database load among 16 queries. Both return identical
indices and scores, so the choice (:mod:`flash_jax.search.choice`, a cost
model measured on the machine at hand, once per process and backend) is
only about speed.

Memory: both layouts, about twice the packed database, plus 14 bytes per
reference (4 dense and 6 transposed on the device, 4 on the host). With less
memory, use one layout alone (``DenseIndex`` or ``TransposedIndex``, same
``build``/``search`` interface, :mod:`flash_jax.search.index`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import numpy as np

from .checks import check_flag, check_packed, check_positive, check_same_words, check_top_k
from .choice import CostModel, measured_model
from .dense import DenseIndex, prepare_refs
from .transposed import TransposedIndex, build_transposed_index

__all__ = ["DECISION_BATCH", "LAYOUTS", "HybridIndex"]

LAYOUTS = ("auto", "dense", "transposed")  #: the values of :attr:`HybridIndex.layout`
DECISION_BATCH = 64  #: queries per layout decision (:attr:`HybridIndex.query_batch`)


@dataclass(frozen=True)
class HybridIndex:
    """One reference database in both layouts; :meth:`search` picks one per query batch.

    Satisfies :class:`flash_jax.search.Index`. The layout rule is written
    once, in :meth:`plan`; :meth:`search` and :meth:`ranked` follow it.

    Attributes:
      dense: the :class:`~flash_jax.search.DenseIndex`.
      transposed: the :class:`~flash_jax.search.TransposedIndex`.
      cost_model: the :class:`~flash_jax.search.CostModel` of the choice;
        None = :func:`~flash_jax.search.measured_model` for this index's
        words per frame (:meth:`model`).
      layout: ``"auto"`` (the cost model per batch of ``query_batch``,
        :meth:`plan`), ``"dense"`` or ``"transposed"`` (that layout alone;
        top-k on the transposed layout needs an index on CPU).
      query_batch: queries per layout decision and per dense kernel call.
    """

    dense: DenseIndex
    transposed: TransposedIndex
    cost_model: CostModel | None = field(default=None, compare=False)
    layout: str = "auto"
    query_batch: int = DECISION_BATCH

    def __post_init__(self):
        if not isinstance(self.dense, DenseIndex):
            raise TypeError(f"dense must be a DenseIndex, got {type(self.dense).__name__}")
        if not isinstance(self.transposed, TransposedIndex):
            raise TypeError(
                f"transposed must be a TransposedIndex, got {type(self.transposed).__name__}"
            )
        if self.cost_model is not None and not isinstance(self.cost_model, CostModel):
            raise TypeError(
                f"cost_model must be a CostModel or None, got {type(self.cost_model).__name__}"
            )
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        object.__setattr__(self, "query_batch", check_positive("query_batch", self.query_batch))
        mine = (self.dense.n_refs, self.dense.n_words)
        theirs = (self.transposed.n_refs, self.transposed.n_words)
        if mine != theirs:
            raise ValueError(
                f"the two layouts hold different databases: dense {mine[0]} references of "
                f"{mine[1]} words, transposed {theirs[0]} of {theirs[1]}"
            )
        # the layouts as searched: the dense one with this index's batch; the transposed
        # one with this index's cost model, which also decides its host-vs-device ranking
        # (None: the measured model, the one model() gives, when it needs one)
        searched = {
            "dense": replace(self.dense, query_batch=self.query_batch),
            "transposed": replace(self.transposed, cost_model=self.cost_model),
        }
        object.__setattr__(self, "_searched", searched)

    @classmethod
    def build(
        cls,
        packed_refs,
        *,
        frame_size=None,
        ref_chunk: int = 512,
        cost_model: CostModel | None = None,
        layout: str = "auto",
        query_batch: int = DECISION_BATCH,
    ) -> HybridIndex:
        """Both layouts of ``packed_refs`` (uint32 ``(n_ref, n_words)``).

        Args:
          packed_refs: packed reference frames (see :func:`flash_jax.pack_frames`).
          frame_size: optional ``(width, height)``, as for
            :meth:`flash_jax.search.DenseIndex.build`.
          ref_chunk: the dense kernel's scan chunk (:func:`flash_jax.prepare_refs`).
          cost_model, layout, query_batch: as the attributes.

        Memory: the two layouts (each about the packed size) and, during the
        build, one block of each in transit; the input is not copied (a
        numpy array is read in place).
        """
        if layout not in LAYOUTS:  # before the (long) build
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        query_batch = check_positive("query_batch", query_batch)
        refs = np.asarray(check_packed("packed_refs", packed_refs))
        transposed = build_transposed_index(refs, frame_size=frame_size)
        dense = prepare_refs(refs, ref_chunk=ref_chunk, frame_size=frame_size)
        return cls(
            dense=dense,
            transposed=transposed,
            cost_model=cost_model,
            layout=layout,
            query_batch=query_batch,
        )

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
        programs on the first call in the process; nothing of this index is
        timed or compiled).
        """
        if self.cost_model is not None:
            return self.cost_model
        return measured_model(n_words=self.n_words)

    def _layouts(self):
        """The two layouts as this index searches them (made once, no data copied)."""
        return self._searched  # set by __post_init__

    def search(
        self, queries, *, k: int | None = None, rac: bool = True
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference(s) of every query (:mod:`flash_jax.search.index`), in the
        layouts of :meth:`plan`; identical results in every layout.

        Raises:
          TypeError / ValueError: as the layouts raise them.
        """
        rac = check_flag("rac", rac)
        parts = self._per_batch("search", queries, k, rac)
        if len(parts) == 1:
            return parts[0]
        return tuple(jnp.concatenate(col) for col in zip(*parts, strict=True))

    def ranked(self, queries, *, k: int, rac: bool):
        """Exact winners ``(s, m, idx)``, int64 numpy ``(n_query, k)`` each, in the layouts
        of :meth:`plan` (:mod:`flash_jax.search.index`)."""
        parts = self._per_batch("ranked", queries, k, rac)
        return tuple(np.concatenate(col) for col in zip(*parts, strict=True))

    def _per_batch(self, method: str, queries, k, rac) -> list:
        """``method`` (``"search"`` or ``"ranked"``) of the layout :meth:`plan` gives each
        batch, in query order: one result per batch."""
        queries = np.asarray(check_packed("queries", queries))
        layouts = self._layouts()
        if self.layout != "auto":
            return [getattr(layouts[self.layout], method)(queries, k=k, rac=rac)]
        if queries.shape[1] != self.dense.n_words or len(queries) == 0:
            return [getattr(layouts["dense"], method)(queries, k=k, rac=rac)]  # its message
        check_top_k(k, self.n_refs)
        return [
            getattr(layouts[chosen], method)(queries[start:stop], k=k, rac=rac)
            for start, stop, chosen in self.plan(queries, k=k)
        ]

    def plan(self, queries, *, k: int | None = None):
        """The layout of each batch of packed ``queries``: the one place of the rule.

        Returns ``[(start, stop, "dense" | "transposed"), ...]`` covering the
        queries in order. With ``layout="auto"``: top-k (``k > 1``) and no
        queries go to the dense layout; otherwise :meth:`model` decides per
        batch of ``query_batch`` (``k`` None or 1: the best match). With
        ``layout="dense"`` or ``"transposed"``: that layout for all.

        Raises:
          TypeError / ValueError: queries that are not uint32 ``(n, n_words)``
          frames of this index.
        """
        queries = np.asarray(check_packed("queries", queries))
        check_same_words(queries.shape[1], self.n_words, "the index has")
        if self.layout != "auto":
            return [(0, len(queries), self.layout)]
        if (k is not None and k > 1) or len(queries) == 0:
            return [(0, len(queries), "dense")]
        model = self.model()
        active = np.bitwise_count(queries).sum(axis=1)
        out = []
        for start in range(0, len(queries), self.query_batch):
            stop = min(start + self.query_batch, len(queries))
            chosen = model.prefer_transposed(stop - start, active[start:stop])
            out.append((start, stop, "transposed" if chosen else "dense"))
        return out
