"""An exact pruned index: group bounds on the device, survivors ranked on the host.

For distinctive places (a query that overlaps a few references much more
than the rest) most references cannot win, and a bound over groups of
references shows it without counting them. Layout, on top of a
:class:`~flash_jax.search.TransposedIndex` of the references (the ``full``
index, which also answers what pruning cannot):

* the references cut into *groups* of ``group`` consecutive ones (32 to
  512, dividing the full index's block); a group's *summary frame* is the OR
  of its members' frames, and its *floor* the smallest member popcount;
* the summary frames as a second transposed index (one bit-row per pixel,
  ``1 / group`` of the full rows).

Search, per batch of consecutive queries (each step one compiled program or
a few numpy calls for the whole batch):

1. *bound*: for every group ``U = |Q AND OR|`` (the transposed index's SWAR
   counting over the summary rows). Every member ``r`` has ``S_r <= U`` and
   ``|R_r| >= floor``, so its RAC key ``S_r / max(|R_r|, |Q|, 1)`` is at most
   ``U / max(floor, |Q|, 1)`` (``U`` without RAC). The program returns the
   group of the largest bound;
2. *seed*: that group's members are counted exactly on the host; the best
   one's key ``K1 = s1 / m1`` is a lower bound of the winner's key;
3. *mask*: the groups whose bound reaches ``K1`` (exact integer
   comparison, so ties are kept): one bit per group (the same counting
   again, fused with the comparison into one packed output);
4. *rank*: the survivors' pieces (``group / 32`` words of each of the
   query's rows) gathered with one numpy indexing, counted and ranked
   exactly on the host (float64 ``S / M``, exact; lowest index on ties).

The winner's group always survives step 3 (its bound is at least the
winner's key, which is at least ``K1``), and so does every group holding a
tie, so the result is the exact argmax of the full search whatever the data.
A query whose survivors would cost more to recount than a search of the full
index (the :class:`~flash_jax.search.CostModel` measured on this machine:
weak matches keep most groups alive) is searched in the full index instead;
so are ``k > 1`` (top-k is routed to the full index's ranking). A query with
no overlap gets index 0 and score 0, as in every layout.

Memory: the full index, plus the summary rows (``(n_pixels + 1) N / (8
group)`` bytes: 1/64 of the rows at the default group of 64) and 8 bytes per
group. CPU only for the host steps (the rows are read through a zero-copy
view); other backends use the full index's own search.

Measurements: ``experiments/results/search_regimes``.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import ranking
from .checks import (
    check_flag,
    check_packed,
    check_padding,
    check_same_words,
    check_top_k,
)
from .choice import CostModel, measured_model
from .compiled import Compiled, on_cpu
from .transposed import (
    MAX_BATCH,
    TransposedIndex,
    active_pixels,
    batch_best,
    build_transposed_index,
    ordered_blocks,
)
from .transposed_programs import INV_SCALE, overlap_slices, position_refs

__all__ = ["GROUPS", "PrunedIndex"]

GROUPS = (32, 64, 128, 256, 512)  #: the group sizes a :class:`PrunedIndex` accepts
_BIG = np.iinfo(np.int32).max


def _seed_one(rows, ids, inv, q_pop, *, rac: bool):
    u = jnp.stack(overlap_slices(rows, ids)).reshape(-1)  # (32 J 16,) position order
    if rac:
        inv_q = jnp.float32(INV_SCALE) / jnp.maximum(q_pop, 1).astype(jnp.float32)
        key = u.astype(jnp.float32) * jnp.minimum(inv.reshape(-1).astype(jnp.float32), inv_q)
    else:
        key = u.astype(jnp.float32)
    top = jnp.max(key)
    pos = jnp.min(jnp.where(key == top, jnp.arange(key.shape[0], dtype=jnp.int32), _BIG))
    return pos, jnp.max(u)


def _seed_impl(rows, ids, inv, q_pop, *, rac: bool):
    """Per query: the position of a group with the largest (float) bound, and ``max U``."""
    one = functools.partial(_seed_one, rac=rac)
    return jax.vmap(one, (None, 0, None, 0))(rows, ids, inv, q_pop)


def _mask_one(rows, ids, floors, q_pop, s1, m1, *, rac: bool, wide: bool):
    u = jnp.stack(overlap_slices(rows, ids))  # (32, J, 16)
    if rac:
        m = jnp.maximum(floors, jnp.maximum(q_pop, 1))
        gt, eq = ranking.compare(u, m, s1, m1, wide=wide)
        keep = gt | eq
    else:
        keep = u >= s1
    bits = keep.astype(jnp.uint32) << jnp.arange(32, dtype=jnp.uint32)[:, None, None]
    return functools.reduce(jnp.bitwise_or, list(bits)).reshape(-1)  # (16 J,)


def _mask_impl(rows, ids, floors, q_pop, s1, m1, *, rac: bool, wide: bool):
    """Per query: bit ``q`` of word ``16 j + l`` set when the group at position ``(q, j,
    l)`` has a bound reaching ``s1 / m1``; uint32 ``(n_q, 16 J)``."""
    one = functools.partial(_mask_one, rac=rac, wide=wide)
    return jax.vmap(one, (None, 0, None, 0, 0, 0))(rows, ids, floors, q_pop, s1, m1)


seed_kernel = Compiled(_seed_impl, ("rac",))
mask_kernel = Compiled(_mask_impl, ("rac", "wide"))


@dataclass(frozen=True)
class PrunedIndex:
    """A transposed index with group bounds (module docstring); exact.

    Attributes:
      full: the :class:`~flash_jax.search.TransposedIndex` of the references.
      summary: the :class:`~flash_jax.search.TransposedIndex` of the groups'
        OR frames (one block).
      group: references per group.
      floors: int32 ``(32, J, 16)`` on the device, the groups' smallest
        member popcount in the summary's position order (0 for padding).
      group_of_bit: int64 ``(16 J, 32)``: the group of bit ``q`` of mask
        word ``w`` (host).
      cost_model: the :class:`~flash_jax.search.CostModel` that decides which
        queries are pruned; None = :func:`~flash_jax.search.measured_model`.
    """

    full: TransposedIndex
    summary: TransposedIndex
    group: int
    floors: jax.Array
    group_of_bit: np.ndarray
    cost_model: CostModel | None = None

    @classmethod
    def build(
        cls,
        packed_refs,
        *,
        frame_size=None,
        group: int = 64,
        ref_chunk: int = 1 << 21,
        cost_model: CostModel | None = None,
        full: TransposedIndex | None = None,
    ) -> PrunedIndex:
        """Build the index of packed references (uint32 ``(n_ref, n_words)``).

        Args:
          packed_refs: the packed reference frames.
          frame_size: optional ``(width, height)`` (as for
            :func:`~flash_jax.search.build_transposed_index`).
          group: references per group, one of :data:`GROUPS` (default 64).
          ref_chunk: the full index's block size (a power of two >= 512).
          cost_model: as the attribute.
          full: an existing :class:`~flash_jax.search.TransposedIndex` of the
            same ``packed_refs`` to reuse (not built again; ``ref_chunk`` and
            ``frame_size`` are then its own).

        Raises:
          TypeError / ValueError: as :func:`~flash_jax.search.build_transposed_index`;
          ValueError for a ``group`` not in :data:`GROUPS`; TypeError for a
          ``cost_model`` that is not a CostModel.
        """
        if not isinstance(group, int | np.integer) or int(group) not in GROUPS:
            raise ValueError(f"group must be one of {GROUPS}, got {group!r}")
        if cost_model is not None and not isinstance(cost_model, CostModel):
            raise TypeError(f"cost_model must be a CostModel or None, got {type(cost_model)}")
        group = int(group)
        if full is None:
            full = build_transposed_index(packed_refs, frame_size=frame_size, ref_chunk=ref_chunk)
        elif not isinstance(full, TransposedIndex):
            raise TypeError(f"full must be a TransposedIndex or None, got {type(full).__name__}")
        refs = np.asarray(check_packed("packed_refs", packed_refs))
        if refs.shape != (full.n_refs, full.n_words):
            raise ValueError(
                f"full indexes {full.n_refs} references of {full.n_words} words, "
                f"packed_refs is {refs.shape}"
            )
        frame_size = full.frame_size
        starts = np.arange(0, full.n_refs, group)
        summary_frames = np.bitwise_or.reduceat(refs, starts, axis=0)
        floors = np.minimum.reduceat(full.ref_popcounts[: full.n_refs], starts)
        summary = build_transposed_index(
            summary_frames, frame_size=frame_size, ref_chunk=1 << 30
        )  # one block
        n_seg = summary.chunk // 512
        pos = position_refs(n_seg)  # (32, J, 16) group at each position
        padded = np.zeros(summary.chunk, np.int32)
        padded[: len(floors)] = floors
        group_of_bit = pos.reshape(32, -1).T.astype(np.int64)  # (16 J, 32)
        return cls(
            full=full,
            summary=summary,
            group=group,
            floors=jax.device_put(padded[pos]),
            group_of_bit=group_of_bit,
            cost_model=cost_model,
        )

    @property
    def n_refs(self) -> int:
        return self.full.n_refs

    @property
    def n_words(self) -> int:
        return self.full.n_words

    @property
    def frame_size(self) -> tuple[int, int] | None:
        return self.full.frame_size

    @property
    def n_groups(self) -> int:
        return -(-self.n_refs // self.group)

    def model(self) -> CostModel:
        """``cost_model``, or the measured one for this index's words per frame."""
        if self.cost_model is not None:
            return self.cost_model
        return measured_model(n_words=self.n_words)

    def search(
        self, queries, *, k: int | None = None, rac: bool = True
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference(s) of every query (identical to every other layout).

        Args:
          queries: uint32 ``(n_query, n_words)`` packed query frames.
          k: None for the best match (``(n_query,)`` results) or the number of
            best matches in rank order (``(n_query, k)``: the full index's
            top-k ranking).
          rac: apply Reference Activity Compensation.

        Returns:
          ``(indices, scores)``: int32 and float32 JAX arrays.

        Raises:
          TypeError / ValueError: as :meth:`TransposedIndex.search`.
        """
        if k is not None:
            return self.full.search(queries, k=k, rac=rac)
        rac = check_flag("rac", rac)
        queries = self._checked(queries)
        s, m, idx = self._best(queries, rac=rac)
        q_pop = np.bitwise_count(queries).sum(axis=1, dtype=np.int32)
        score = ranking.host_scores(s, m, q_pop, rac=rac)
        return jax.device_put(idx.astype(np.int32)), jax.device_put(score)

    def ranked(self, queries, *, k: int, rac: bool):
        """Exact winners ``(s, m, idx)``, int64 numpy ``(n_query, k)`` each (rank order).

        ``k > 1``: the full index's ranking. Checks as :meth:`search`.
        """
        k = check_top_k(k, self.n_refs, name="k")
        if k > 1:
            return self.full.ranked(queries, k=k, rac=rac)
        rac = check_flag("rac", rac)
        queries = self._checked(queries)
        return tuple(x.reshape(-1, 1) for x in self._best(queries, rac=rac))

    def survivors(self, queries, *, rac: bool = True):
        """How much each query's bounds prune: ``(groups kept, routed)``, numpy ``(n_query,)``.

        ``groups kept`` (int64) is the number of groups whose bound reaches
        the seed (0 for a query that overlaps nothing), out of
        :attr:`n_groups`; ``routed`` (bool) marks the queries :meth:`search`
        sends to the full index (their survivors would cost more to recount
        than a full search). Runs the bound programs only (no ranking).
        """
        rac = check_flag("rac", rac)
        queries = self._checked(queries)
        kept = np.zeros(len(queries), np.int64)
        routed = np.zeros(len(queries), bool)
        self._best(queries, rac=rac, stats=(kept, routed))
        return kept, routed

    # ------------------------------------------------------------------ internals

    def _checked(self, queries) -> np.ndarray:
        queries = np.asarray(check_packed("queries", queries))
        check_same_words(queries.shape[1], self.n_words, "the index has")
        if len(queries):
            check_padding("queries", queries, self.full.n_pixels, self.frame_size)
        return queries

    def _best(self, queries: np.ndarray, *, rac: bool, stats=None):
        """Exact ``(s, m, idx)`` int64 ``(n_query,)`` of checked queries.

        ``stats = (kept, routed)`` arrays: filled as :meth:`survivors`
        returns them, and nothing is ranked.
        """
        n_query = len(queries)
        out = tuple(np.zeros(n_query, np.int64) for _ in range(3))
        if n_query == 0:
            return out
        if not on_cpu(self.full.blocks[0]):  # the host steps read the rows on the host
            return tuple(x[:, 0] for x in self.full.ranked(queries, k=1, rac=rac))
        q_pop, q_rows, pixels = active_pixels(queries)
        routed = []
        for members, ids, blk_pop in ordered_blocks(
            q_pop, q_rows, pixels, self.full.n_pixels, MAX_BATCH
        ):
            best, rest, kept = self._batch(ids, blk_pop, len(members), rac=rac, rank=stats is None)
            for o, b in zip(out, best, strict=True):
                o[members] = b
            routed.append(members[rest])
            if stats is not None:
                stats[0][members] = kept
                stats[1][members[rest]] = True
        routed = np.concatenate(routed)
        if len(routed) and stats is None:  # weak matches: the full index
            full = dataclasses.replace(self.full, cost_model=self.model())  # shares the arrays
            best = full.ranked(queries[routed], k=1, rac=rac)
            for o, b in zip(out, best, strict=True):
                o[routed] = b[:, 0]
        return out

    def _recount(self, ids, q_pop, qi, gi, *, rac: bool):
        """Exact best ``(s, m, idx)`` per query over the groups ``gi`` (pairs ``(qi, gi)``
        sorted by query then group), merged over the full index's blocks."""
        full = self.full
        per_block = full.chunk // self.group
        piece = self.group // 32
        best = None
        block_of = gi // per_block
        for b in np.unique(block_of):
            sel = block_of == b
            rows = np.asarray(full.blocks[b])
            pops = full.ref_popcounts[b * full.chunk : (b + 1) * full.chunk]
            s, m, local = batch_best(
                rows, ids, q_pop, qi[sel], gi[sel] - b * per_block, pops, rac=rac, piece=piece
            )
            # queries with no pair in this block got (0, 1, 0): drop them from the merge
            hit = np.zeros(len(s), bool)
            hit[qi[sel]] = True
            s = np.where(hit, s, -1)
            best = ranking.host_merge_best(best, (s, m, local + b * full.chunk))
        return best

    def _batch(self, ids, q_pop, n: int, *, rac: bool, rank: bool = True):
        """Exact winners of one padded batch of ``n`` queries, and the queries routed away.

        Returns ``((s, m, idx) int64 (n,), routed, kept)``: ``routed`` the
        positions (in the batch) of the queries whose survivors cost more to
        recount than a full search (their entries are placeholders), ``kept``
        the surviving groups per query. ``rank=False`` stops before the
        ranking (placeholders everywhere).
        """
        summary = self.summary
        rows, inv = summary.blocks[0], summary.block_inverse[0]
        pos, u_max = seed_kernel(rows, ids, inv, q_pop, rac=rac, on_cpu=True)
        pos, u_max = np.asarray(pos)[:n], np.asarray(u_max)[:n]
        ids_h, q_pop_h = ids[:n], np.asarray(q_pop[:n])
        live = np.flatnonzero(u_max > 0)  # the rest overlap nothing: index 0, score 0
        s_out, m_out, i_out = np.zeros(n, np.int64), np.ones(n, np.int64), np.zeros(n, np.int64)
        if not len(live):
            return (s_out, m_out, i_out), np.zeros(0, np.int64), np.zeros(n, np.int64)
        seed_group = self.group_of_bit.T.reshape(-1)[pos[live]]  # position -> group
        s1, m1, _ = self._recount(ids_h, q_pop_h, live, seed_group, rac=rac)
        s1 = np.where(u_max > 0, s1, 1).astype(np.int32)  # dead queries: any positive floor
        m1 = np.where(u_max > 0, m1, 1).astype(np.int32)
        pad = ids.shape[0]
        s1p, m1p = np.ones(pad, np.int32), np.ones(pad, np.int32)
        s1p[:n], m1p[:n] = s1, m1
        wide = ranking.needs_wide(self.full.n_pixels)
        words = mask_kernel(
            rows, ids, self.floors, q_pop, s1p, m1p, rac=rac, wide=wide, on_cpu=True
        )
        words = np.array(np.asarray(words)[:n])  # writable; slicing on the host
        words[u_max <= 0] = 0
        n_cand = np.bitwise_count(words).sum(axis=1, dtype=np.int64)
        model = self.model()
        rows_b = ids.shape[1]
        full_cost = model.transposed_cost(rows_b) * self.n_refs
        # a survivor costs its query's pieces: host recount per pixel and 512 references
        pieces = np.maximum(q_pop_h, 1) * n_cand * (self.group / 512)
        rate = model.host_recount
        limit = full_cost / rate if rate > 0 else np.inf  # pieces a full search costs
        routed = np.flatnonzero((pieces > limit) & (u_max > 0))
        if not rank:
            return (s_out, m_out, i_out), routed, n_cand
        if len(routed):
            words[routed] = 0
        qw, w = np.nonzero(words)
        bits = np.unpackbits(words[qw, w].view(np.uint8).reshape(-1, 4), axis=1, bitorder="little")
        cq, cb = np.nonzero(bits)
        qi = qw[cq]
        gi = self.group_of_bit[w[cq], cb]
        order = np.lexsort((gi, qi))
        qi, gi = qi[order], gi[order]
        if len(qi):
            s, m, idx = self._recount(ids_h, q_pop_h, qi, gi, rac=rac)
            done = np.zeros(n, bool)
            done[qi] = True
            s_out = np.where(done, s, s_out)
            m_out = np.where(done, m, m_out)
            i_out = np.where(done, idx, i_out)
        return (s_out, m_out, i_out), routed, n_cand
