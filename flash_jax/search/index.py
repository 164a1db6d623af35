"""The index contract, written once: what every searchable reference set answers.

An *index* is a reference database laid out for search, built once
(``SomeIndex.build(packed_refs, *, frame_size=None, **layout_options)``) and
searched many times. Every index of the package (:class:`DenseIndex`,
:class:`TransposedIndex`, :class:`HybridIndex`, :class:`ShardedIndex`,
:class:`CountIndex`) satisfies :class:`Index`, and so may any user class:
the wrappers (:class:`ShardedIndex`) and the callers (methods, evaluation,
the online localizer) use nothing else.

Attributes:

* ``n_refs``: references in the index (>= 1);
* ``n_words``: values per query frame: uint32 words of a packed binary
  frame, or ``H * W`` pixel counts of a count frame (:class:`CountIndex`);
* ``frame_size``: the frames' ``(width, height)`` when the index knows it,
  else None. An index that knows it rejects packed queries with padding
  bits set (bits past ``W * H``); a caller that knows its queries' frame
  size checks it with :func:`check_query_frame_size`.

``search(queries, *, k=None, rac=True) -> (indices, scores)``:

* ``queries``: ``(n_query, ...)`` frames of the index's kind (packed uint32
  ``(n_query, n_words)`` for the Flash indexes);
* ``k``: None for the best match, results ``(n_query,)``; an int ``1 <= k
  <= n_refs`` for the ``k`` best in rank order, results ``(n_query, k)``;
* ``rac``: Reference Activity Compensation (a bool);
* returns int32 ``indices[query]`` into the references and float32
  ``scores`` of the same shape (JAX arrays), best first;
* ranking is exact and deterministic on every backend: ties go to the lowest
  reference index; an empty query (no active pixel) gets index 0 and score 0;
  zero queries give ``(0,)`` (or ``(0, k)``) results;
* errors: TypeError for queries of the wrong dtype or a ``rac`` / ``k`` of
  the wrong type, ValueError for a wrong shape, another word count, padding
  bits set, or ``k`` out of range, each naming the value.

``ranked(queries, *, k, rac) -> (s, m, idx)``: the exact winners behind
``search``, int64 numpy ``(n_query, k)`` each, in rank order: ``s`` the
overlap ``|Q AND R|``, ``m`` the RAC denominator ``max(|R|, |Q|, 1)`` (1
without RAC), ``idx`` the reference. For a Flash index candidate ``a`` ranks
before ``b`` when ``s_a / m_a > s_b / m_b``, or equal and ``idx_a < idx_b``
(:mod:`flash_jax.search.ranking`); float32 scores alone do not rank exactly,
so merges of several indexes' results (:class:`ShardedIndex`) merge these.
A count index ranks the other way and says so with the class attribute
``higher_is_better = False`` (lower ``s / m`` first, ``s`` the distance key,
see :mod:`flash_jax.search.count`); an index without the attribute ranks
higher first. Merges refuse to mix the two orders.

Options that tune a layout (query batch sizes, where the ranking runs, the
cost model of a layout choice, shard concurrency) are fields fixed when the
index is built; ``dataclasses.replace(index, query_batch=...)`` makes a
variant that shares the laid-out arrays.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

from .checks import check_frame_size

if TYPE_CHECKING:
    import jax

__all__ = ["Index", "check_query_frame_size"]


@runtime_checkable
class Index(Protocol):
    """A searchable reference set (the contract of the module docstring)."""

    @property
    def n_refs(self) -> int: ...

    @property
    def n_words(self) -> int: ...

    @property
    def frame_size(self) -> tuple[int, int] | None: ...

    def search(
        self, queries, *, k: int | None = None, rac: bool = True
    ) -> tuple[jax.Array, jax.Array]:
        """``(indices, scores)``: int32 and float32, ``(n_query,)`` or ``(n_query, k)``."""
        ...

    def ranked(self, queries, *, k: int, rac: bool):
        """``(s, m, idx)``: the exact winners, int64 numpy ``(n_query, k)`` each."""
        ...


def check_query_frame_size(index: Index, frame_size) -> None:
    """ValueError if queries of ``frame_size`` ``(width, height)`` cannot query ``index``.

    Either may be unknown (None): then nothing is checked.
    """
    check_frame_size(frame_size, index.frame_size)
