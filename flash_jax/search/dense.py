"""The dense layout: one packed frame per reference, every reference read per query batch.

Contract: :func:`flash_match` / :meth:`DenseIndex.search` return, for every
query, the best reference(s) under the exact Flash ranking of
:mod:`flash_jax.search.ranking` (``S / max(|R|, |Q|, 1)`` with RAC, ``S``
without; ties to the lowest reference index, also across chunks and blocks)
with the float32 score ``S_w`` (``S`` without RAC), bit-identical to a
rational reference. Per chunk the float32 candidate filter and the exact
integer comparison of the ranking module pick the winner; chunk winners
merge into the running best with the same comparison.

Layout: the database is laid out once (:func:`prepare_refs`) in equal
*blocks* of at most 65,536 references, one device array each, every block as
``(chunks, chunk // 16, n_words, 16)`` uint32: each row of 16 consecutive
references is one 512-bit vector per word. A search is a Python loop over
the blocks (one compiled call per block, the running best carried from block
to block). Two compute layouts share the blocks:

* *references in lanes* (query blocks of fewer than 8 queries): per query,
  an unrolled chain of ``popcount(q[w] & row[w])`` adds over the words, 16
  references per vector, over the whole block in one program of its own (as
  the only operation of its program XLA:CPU splits it over the cores); a
  second program reduces the block's overlaps (``4 * block_refs`` bytes of
  scratch per query);
* *queries in lanes* (8 or more queries): the queries are transposed to
  ``(query_blocks, n_words, 16)``; each database word is broadcast against
  16 queries. A software-pipelined ``lax.scan`` over the chunks of the block
  keeps each chunk in cache while all queries see it (scratch
  ``O(query_batch x chunk)``).

Cost: ``n_refs * n_words * 4`` bytes read per query (small batches) or per
batch (queries in lanes), plus ``n_words`` popcounts per reference and query.
One compilation per (query_batch, block shape, rac, top_k, layout); a short
last query batch is padded and the blocks are equal, so repeated calls never
recompile. Programs are compiled through :mod:`flash_jax.search.compiled`
(CPU options on CPU only). Measurements: ``experiments/results/search_notes.md``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import ranking
from .checks import (
    check_chunk,
    check_database,
    check_flag,
    check_frame_size,
    check_packed,
    check_padding,
    check_positive,
    check_same_words,
    check_top_k,
    frame_pixels,
    next_pow2,
)
from .compiled import Compiled, on_cpu

__all__ = [
    "DenseIndex",
    "flash_match",
    "flash_overlaps",
    "flash_scores",
    "prepare_refs",
]

_TRACE_COUNT = {"search": 0}
_ROW = 16  # references per layout row (one 512-bit vector of uint32)
LANES = 16  # queries per lane block in the queries-in-lanes layout
LANES_FROM = 8  # query blocks at least this large use the queries-in-lanes layout
_UNROLL_WORDS = 256  # frames up to this many words unroll the whole word sum
_WORD_GROUP = 128  # wider frames: a fori_loop over groups of this many unrolled words
_BLOCK_REFS = 1 << 16  # default references per block (one kernel call each)


@dataclass(frozen=True)
class DenseIndex:
    """A reference database laid out for the dense kernel (device arrays).

    The database is cut into ``n_blocks`` blocks of ``block_refs`` references
    (the last one zero-padded); each block is one device array, and one
    kernel call searches one block. Build one with :meth:`build` (or
    :func:`prepare_refs`), search it with :meth:`search` (or
    :func:`flash_match`); it satisfies :class:`flash_jax.search.Index`.

    Memory: the packed database's size on the device (``n_refs * n_words * 4``
    bytes, rounded up to whole blocks) plus 4 bytes per reference; building
    copies the database to the device block by block (no second full copy).

    Attributes:
      blocks: per block, uint32 ``(chunks_per_block, chunk // row,
        padded_words, row)``: ``row = min(16, chunk)`` consecutive references
        per row, word-major inside a row, zero-padded past ``n_refs`` (and, for
        frames wider than 256 words, past ``n_words`` to a multiple of 128
        words).
      block_popcounts: per block, int32 ``(chunks_per_block, chunk)``, ``|R|``
        per reference (0 for padding).
      n_refs: number of real references.
      frame_words: words per packed frame (``n_words``).
      frame_size: ``(width, height)`` of the frames when known (then queries
        with padding bits set are rejected), else None.
    """

    blocks: tuple[jax.Array, ...]
    block_popcounts: tuple[jax.Array, ...]
    n_refs: int
    frame_words: int
    frame_size: tuple[int, int] | None = None
    query_batch: int = 256

    def __post_init__(self):
        object.__setattr__(self, "query_batch", check_positive("query_batch", self.query_batch))

    @classmethod
    def build(
        cls,
        packed_refs,
        *,
        frame_size=None,
        ref_chunk: int = 512,
        ref_block: int = _BLOCK_REFS,
        query_batch: int = 256,
    ) -> DenseIndex:
        """The dense layout of uint32 ``(n_ref, n_words)`` ``packed_refs`` (:func:`prepare_refs`).

        Args:
          packed_refs: packed reference frames (numpy or JAX).
          frame_size: optional ``(width, height)``: checked against the word
            count, padding bits of the references must be zero, and queries
            with padding bits set are rejected by :meth:`search`.
          ref_chunk, ref_block: as for :func:`prepare_refs`.
          query_batch: queries per compiled call of :meth:`search` (the
            attribute; as for :func:`flash_match`).
        """
        index = prepare_refs(
            packed_refs, ref_chunk=ref_chunk, ref_block=ref_block, frame_size=frame_size
        )
        return replace(index, query_batch=query_batch)

    @property
    def n_pixels(self) -> int:
        """Pixels per frame: ``W * H`` when ``frame_size`` is known, else ``32 * n_words``."""
        if self.frame_size is None:
            return 32 * self.n_words
        return int(self.frame_size[0]) * int(self.frame_size[1])

    def search(
        self, queries, *, k: int | None = None, rac: bool = True
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference(s) of every query (:mod:`flash_jax.search.index`): :func:`flash_match`.

        Args:
          queries: uint32 ``(n_query, n_words)`` packed query frames.
          k: None for the best match (results ``(n_query,)``), an int for the
            ``k`` best in rank order (``(n_query, k)``).
          rac: apply Reference Activity Compensation.

        Returns:
          ``(indices, scores)``: int32 and float32 JAX arrays.
        """
        return flash_match(queries, self, rac=rac, k=k, query_batch=self.query_batch)

    def ranked(self, queries, *, k: int, rac: bool):
        """Exact winners ``(s, m, idx)`` of every query, int64 numpy ``(n_query, k)`` each.

        The contract of :mod:`flash_jax.search.index`; checks as :meth:`search`.
        """
        queries, index, rac, k, query_batch = _checked(
            queries, self, rac=rac, k=k, query_batch=self.query_batch, ref_chunk=512,
            frame_size=None,
        )  # fmt: skip
        n_query = queries.shape[0]
        out = tuple(np.zeros((n_query, k), np.int64) for _ in range(3))
        if n_query == 0:
            return out
        wide = ranking.needs_wide(index.n_words * 32)
        blocks, lanes = _batches(queries, query_batch)
        for start, valid, block in blocks:
            best = _best(block, index, rac=rac, top_k=k, wide=wide, lanes=lanes)
            for o, b in zip(out, best, strict=True):
                o[start : start + valid] = np.asarray(b).reshape(-1, k)[:valid]
        return out

    @property
    def n_words(self) -> int:
        return int(self.frame_words)

    @property
    def chunk(self) -> int:
        """References per scan step."""
        shape = self.blocks[0].shape
        return int(shape[1] * shape[3])

    @property
    def block_refs(self) -> int:
        """References per block (a multiple of ``chunk``)."""
        return int(self.blocks[0].shape[0]) * self.chunk

    @property
    def n_blocks(self) -> int:
        return len(self.blocks)

    @property
    def popcounts(self) -> np.ndarray:
        """int32 ``(n_refs,)``: ``|R|`` per reference (a host copy)."""
        flat = [np.asarray(p).reshape(-1) for p in self.block_popcounts]
        return np.concatenate(flat)[: self.n_refs]


def prepare_refs(
    refs, *, ref_chunk: int = 512, ref_block: int = _BLOCK_REFS, frame_size=None
) -> DenseIndex:
    """Lay a packed database out for :func:`flash_match` (once; reuse it).

    Args:
      refs: uint32 ``(n_ref, n_words)`` packed reference frames (numpy or a
        JAX array; a numpy database is copied to the device block by block).
      ref_chunk: references per scan step of the batched kernel, a power of
        two (default 512, see ``experiments/results/search_notes.md``; it is
        capped at the database size rounded up to a power of two; memory per
        step is ``query_batch * ref_chunk * 4`` bytes).
      ref_block: at most this many references per block, a power of two
        (default 65,536 = 46 MB of 175-word frames). One kernel call searches
        one block; the blocks are made equal (a whole number of chunks each),
        so all calls share one compilation. Queries in blocks of fewer than 8
        need ``query_batch * ref_block * 4`` bytes of scratch.
      frame_size: optional ``(width, height)`` of the frames (see
        :meth:`DenseIndex.build`).

    Returns:
      A :class:`DenseIndex` on the default device.

    Raises:
      TypeError: non-uint32 input.
      ValueError: wrong shape, empty database, invalid ``ref_chunk`` or
        ``ref_block``, word count not matching ``frame_size``, padding bits set.
    """
    refs = check_database("refs", refs)
    n_pixels = frame_pixels(frame_size, refs.shape[1], name="refs")
    check_padding("refs", refs, n_pixels, frame_size)
    if frame_size is not None:
        frame_size = (int(frame_size[0]), int(frame_size[1]))
    ref_chunk = min(check_chunk(ref_chunk), next_pow2(refs.shape[0]))
    ref_block = check_chunk(ref_block, name="ref_block")
    n_refs, n_words = (int(x) for x in refs.shape)
    n_chunks = -(-n_refs // ref_chunk)
    most = max(1, ref_block // ref_chunk)  # chunks per block at most
    per_block = -(-n_chunks // -(-n_chunks // most))  # equal blocks, each <= most chunks
    size = per_block * ref_chunk
    blocks, pops = [], []
    for lo in range(0, n_refs, size):
        block = jax.device_put(refs[lo : lo + size])  # one copy (jnp.asarray held two)
        words, pop = _layout(block, n_chunks=per_block, chunk=ref_chunk)
        blocks.append(words)
        pops.append(pop)
    return DenseIndex(
        blocks=tuple(blocks),
        block_popcounts=tuple(pops),
        n_refs=n_refs,
        frame_words=n_words,
        frame_size=frame_size,
    )


@functools.partial(jax.jit, static_argnames=("n_chunks", "chunk"))
def _layout(refs, *, n_chunks, chunk):
    n_refs, n_words = refs.shape
    row = min(_ROW, chunk)
    width = _padded_words(n_words)
    padded = jnp.zeros((n_chunks * chunk, width), jnp.uint32).at[:n_refs, :n_words].set(refs)
    pops = jnp.sum(lax.population_count(padded), axis=1, dtype=jnp.int32)
    words = padded.reshape(n_chunks, chunk // row, row, width).transpose(0, 1, 3, 2)
    return words, pops.reshape(n_chunks, chunk)


# --------------------------------------------------------------------------- overlaps


def _padded_words(n_words: int) -> int:
    if n_words <= _UNROLL_WORDS:
        return n_words
    return -(-n_words // _WORD_GROUP) * _WORD_GROUP


def _word_groups(fn, q, rows, *, q_axis: int):
    """``fn(q, rows)`` summed over groups of words (one unrolled group per loop step).

    Frames up to ``_UNROLL_WORDS`` words are summed in one unrolled chain; wider
    ones (346x260 = 2,812 words) in a ``fori_loop`` over groups of
    ``_WORD_GROUP`` words, which keeps the compile time small.
    """
    n_words = rows.shape[1]
    if n_words <= _UNROLL_WORDS:
        return fn(q, rows)

    def body(g, acc):
        start = g * _WORD_GROUP
        q_g = lax.dynamic_slice_in_dim(q, start, _WORD_GROUP, axis=q_axis)
        rows_g = lax.dynamic_slice_in_dim(rows, start, _WORD_GROUP, axis=1)
        return acc + fn(q_g, rows_g)

    first = fn(
        lax.slice_in_dim(q, 0, _WORD_GROUP, axis=q_axis),
        lax.slice_in_dim(rows, 0, _WORD_GROUP, axis=1),
    )
    return lax.fori_loop(1, n_words // _WORD_GROUP, body, first)


def _overlaps_refs_in_lanes(q, rows):
    """``S`` of one query ``q (n_words,)`` against ``rows (n_rows, n_words, row)``.

    Returns uint32 ``(n_rows, row)``; see :func:`_flat_overlaps`.

    An unrolled chain of elementwise adds over the words: XLA compiles it to one
    vectorised ``popcount`` loop, 16 references per vector.
    """
    acc = lax.population_count(q[0] & rows[:, 0, :])
    for w in range(1, rows.shape[1]):
        acc = acc + lax.population_count(q[w] & rows[:, w, :])
    return acc


def _overlaps_queries_in_lanes(q_t, rows):
    """``S[ref, query]`` of a lane-blocked batch ``q_t (n_blocks, n_words, lanes)``.

    Each database word is broadcast against a block of queries, references
    outermost so that a row of the database is loaded once
    for every query block. Returns uint32 ``(chunk, n_blocks, lanes)``; see
    :func:`_flat_overlaps`.
    """
    n_rows, n_words, row = rows.shape
    # reference-major (chunk, n_words): a transposed copy of the chunk, so that XLA
    # broadcasts one scalar per (reference, word); indexing the row layout directly
    # compiled to a ~10x slower loop.
    refs = rows.transpose(0, 2, 1).reshape(n_rows * row, n_words)
    acc = lax.population_count(refs[:, None, 0, None] & q_t[None, :, 0, :])
    for w in range(1, n_words):
        acc = acc + lax.population_count(refs[:, None, w, None] & q_t[None, :, w, :])
    return acc


def _flat_overlaps(acc, *, lanes: bool):
    """Raw overlap accumulators -> int32 ``S[ref, query]`` (lanes) or ``S[query, ref]``.

    Kept separate on purpose: the scan carries the raw uint32 accumulators, and
    this cast + reshape runs on them in the next step. Casting or reshaping
    before the carry made XLA compile a slower popcount loop
    (``experiments/results/search_notes.md``).
    """
    if lanes:
        chunk, n_blocks, n_lanes = acc.shape
        return acc.astype(jnp.int32).reshape(chunk, n_blocks * n_lanes)
    n_q, n_rows, row = acc.shape
    return acc.astype(jnp.int32).reshape(n_q, n_rows * row)


# --------------------------------------------------------------------------- the kernel


def _query_pops(queries):
    return jnp.sum(lax.population_count(queries), axis=1, dtype=jnp.int32)


def _pad_words(queries, width: int):
    """Zero words up to ``width`` (frames wider than ``_UNROLL_WORDS`` are padded)."""
    extra = width - queries.shape[1]
    return jnp.pad(queries, ((0, 0), (0, extra))) if extra else queries


def _reduce(best, acc, pops, base, n_refs, q_pop, *, lanes, rac, top_k, wide):
    """Merge the overlaps ``acc`` of references ``base ..`` into the running ``best``.

    ``acc`` is raw (see :func:`_flat_overlaps`), ``pops`` int32 ``(n,)`` their
    ``|R|``; references at or past ``n_refs`` (padding) are masked out.
    """
    s = _flat_overlaps(acc, lanes=lanes)
    n, n_q = pops.shape[0], q_pop.shape[0]
    axis, q_shape, r_shape = (0, (1, n_q), (n, 1)) if lanes else (1, (n_q, 1), (1, n))
    lane = jnp.arange(n, dtype=jnp.int32)
    s = jnp.where((base + lane).reshape(r_shape) < n_refs, s, -1)
    if rac:
        m = jnp.maximum(jnp.maximum(pops.reshape(r_shape), q_pop.reshape(q_shape)), 1)
    else:
        m = jnp.ones((1, 1), jnp.int32)
    m = jnp.broadcast_to(m, s.shape)
    if top_k == 1:
        best_c = ranking.exact_best(s, m, axis=axis, rac=rac, wide=wide)
        s_c, m_c, i_c = (x.reshape(n_q) for x in best_c)
        i_c = jnp.where(s_c >= 0, base + i_c, ranking.INVALID_INDEX)
        return ranking.keep_better(best, (s_c, m_c, i_c), wide=wide)
    if axis == 0:
        s, m = s.T, m.T
    idx = jnp.broadcast_to((base + lane)[None, :], s.shape)
    merge = functools.partial(ranking.merge_top_k, k=top_k, wide=wide)
    return jax.vmap(merge)(best, (s, m, idx))


def _scan_block(queries, ref_words, ref_pops, start, n_refs, best, *, rac, top_k, wide, lanes):
    """The running ``best`` of a query block merged with one block of references.

    ``ref_words``/``ref_pops`` are one block of the :class:`DenseIndex`
    layout, whose first reference has global index ``start``. ``lanes``
    selects the compute layout (module docstring). The scan is
    software-pipelined: step ``c`` computes the overlaps of chunk ``c`` into
    the carry and reduces those of chunk ``c - 1``.
    """
    n_q = queries.shape[0]
    queries = _pad_words(queries, ref_words.shape[2])
    n_words = queries.shape[1]
    chunk = ref_words.shape[1] * ref_words.shape[3]
    q_pop = _query_pops(queries)
    if lanes:
        # scores laid out [ref, query]: reduce over axis 0, queries stay in vector lanes
        q_t = queries.reshape(n_q // LANES, LANES, n_words).transpose(0, 2, 1)
        overlaps = lambda rows: _word_groups(_overlaps_queries_in_lanes, q_t, rows, q_axis=1)  # noqa: E731
        acc_shape = (chunk, n_q // LANES, LANES)
    else:
        one = functools.partial(_word_groups, _overlaps_refs_in_lanes, q_axis=0)
        overlaps = lambda rows: jax.vmap(one, (0, None))(queries, rows)  # noqa: E731
        acc_shape = (n_q, ref_words.shape[1], ref_words.shape[3])
    reduce = functools.partial(
        _reduce, n_refs=n_refs, q_pop=q_pop, lanes=lanes, rac=rac, top_k=top_k, wide=wide
    )

    def step(carry, xs):
        best, prev_acc, prev_pops, prev_base = carry
        rows, pops, c = xs
        acc = overlaps(rows)
        best = reduce(best, prev_acc, prev_pops, prev_base)
        return (best, acc, pops, start + c * chunk), None

    # chunk "-1": all padding (index past n_refs), so the first reduction is a no-op.
    init = (
        best,
        jnp.zeros(acc_shape, jnp.uint32),
        jnp.zeros((chunk,), jnp.int32),
        jnp.int32(ranking.INVALID_INDEX - chunk),
    )
    xs = (ref_words, ref_pops, jnp.arange(ref_words.shape[0], dtype=jnp.int32))
    (best, last_acc, last_pops, last_base), _ = lax.scan(step, init, xs)
    return reduce(best, last_acc, last_pops, last_base)


def search_block(queries, ref_words, ref_pops, n_refs, *, rac, top_k, wide, lanes):
    """Exact running best ``(s, m, local idx)`` of a query block over one laid-out block.

    The per-device program of the sharded index: ``queries`` uint32 ``(n_q,
    n_words)`` (``n_q`` a multiple of 16 when ``lanes``), ``ref_words`` /
    ``ref_pops`` one block of the :class:`DenseIndex` layout, ``n_refs`` its
    real references (the rest is masked: ``s = -1``). Returns the triples of
    :mod:`flash_jax.search.ranking`, ``(n_q,)`` or ``(n_q, top_k)`` each.
    """
    _TRACE_COUNT["search"] += 1  # runs at trace time only: counts compilations
    best = ranking.initial_best(queries.shape[0], top_k)
    best = _scan_block(
        queries, ref_words, ref_pops, 0, n_refs, best, rac=rac, top_k=top_k, wide=wide, lanes=lanes
    )
    return best


def _scan_step(queries, ref_words, ref_pops, start, n_refs, best, **options):
    _TRACE_COUNT["search"] += 1  # runs at trace time only: counts compilations
    return _scan_block(queries, ref_words, ref_pops, start, n_refs, best, lanes=True, **options)


def _block_overlaps(queries, ref_words):
    """uint32 ``(n_q, n_rows, row)`` overlaps of few queries with a whole block, in one loop.

    A separate computation on purpose: as the only operation of its program,
    XLA:CPU splits this loop over the cores (inside a scan it runs on one
    thread; ``experiments/results/search_notes.md``).
    """
    _TRACE_COUNT["search"] += 1  # runs at trace time only: counts compilations
    n_chunks, per_chunk, width, row = ref_words.shape
    rows = ref_words.reshape(n_chunks * per_chunk, width, row)
    queries = _pad_words(queries, width)
    one = functools.partial(_word_groups, _overlaps_refs_in_lanes, q_axis=0)
    return jax.vmap(one, (0, None))(queries, rows)


def _block_reduce(best, acc, ref_pops, start, n_refs, queries, *, rac, top_k, wide):
    _TRACE_COUNT["search"] += 1  # runs at trace time only: counts compilations
    pops = ref_pops.reshape(-1)
    n_q = queries.shape[0]
    acc = acc.reshape(n_q, pops.shape[0] // acc.shape[2], acc.shape[2])
    return _reduce(
        best, acc, pops, start, n_refs, _query_pops(queries),
        lanes=False, rac=rac, top_k=top_k, wide=wide,
    )  # fmt: skip


def _block_finish(best, queries, *, rac):
    s, m, idx = best
    return idx, ranking.scores(s, m, _query_pops(queries), rac=rac)


_OPTIONS = ("rac", "top_k", "wide")
_scan_kernel = Compiled(_scan_step, _OPTIONS)
_overlaps_kernel = Compiled(_block_overlaps)
_reduce_kernel = Compiled(_block_reduce, _OPTIONS)
_finish_kernel = Compiled(_block_finish, ("rac",))
_initial_kernel = jax.jit(ranking.initial_best, static_argnums=(0, 1))


def _best(block, prepared: DenseIndex, *, rac: bool, top_k: int, wide: bool, lanes: bool):
    """Exact running best ``(s, m, idx)`` of one padded query block over every block."""
    cpu = on_cpu(prepared.blocks[0])
    options = {"rac": rac, "top_k": top_k, "wide": wide}
    n_refs = np.int32(prepared.n_refs)
    best = _initial_kernel(block.shape[0], top_k)
    for b, (words, pops) in enumerate(zip(prepared.blocks, prepared.block_popcounts, strict=True)):
        start = np.int32(b * prepared.block_refs)
        if lanes:
            best = _scan_kernel(block, words, pops, start, n_refs, best, on_cpu=cpu, **options)
        else:
            acc = _overlaps_kernel(block, words, on_cpu=cpu)
            best = _reduce_kernel(best, acc, pops, start, n_refs, block, on_cpu=cpu, **options)
    return best


def _search(block, prepared: DenseIndex, *, rac: bool, top_k: int, wide: bool, lanes: bool):
    """``(idx, score)`` of one padded query block over every block of ``prepared``."""
    best = _best(block, prepared, rac=rac, top_k=top_k, wide=wide, lanes=lanes)
    return _finish_kernel(best, block, rac=rac, on_cpu=on_cpu(prepared.blocks[0]))


def _batches(queries, query_batch: int):
    """``(start, valid, padded block)`` per compiled call, and whether it uses lanes."""
    n_query = queries.shape[0]
    batch = int(min(query_batch, n_query))
    lanes = batch >= LANES_FROM
    if lanes:
        batch = -(-batch // LANES) * LANES
    out = []
    for start in range(0, n_query, batch):
        block = queries[start : start + batch]
        valid = block.shape[0]
        if valid < batch:
            pad = np.pad if isinstance(block, np.ndarray) else jnp.pad
            block = pad(block, ((0, batch - valid), (0, 0)))
        out.append((start, valid, jnp.asarray(block)))
    return out, lanes


def _checked(queries, refs, *, rac, k, query_batch, ref_chunk, frame_size):
    """The checks of :func:`flash_match`: ``(queries, index, rac, k, query_batch)``."""
    rac = check_flag("rac", rac)
    queries = check_packed("queries", queries)
    prepared = refs if isinstance(refs, DenseIndex) else prepare_refs(refs, ref_chunk=ref_chunk)
    check_same_words(queries.shape[1], prepared.n_words, "the references have", prepared.frame_size)
    check_frame_size(frame_size, prepared.frame_size)
    check_padding("queries", queries, prepared.n_pixels, prepared.frame_size)
    k = check_top_k(k, prepared.n_refs)
    query_batch = check_positive("query_batch", query_batch)
    return queries, prepared, rac, k, query_batch


def flash_match(
    queries,
    refs,
    *,
    rac: bool = True,
    k: int | None = None,
    query_batch: int = 256,
    ref_chunk: int = 512,
    frame_size=None,
) -> tuple[jax.Array, jax.Array]:
    """Best reference(s) for every query, over the whole database (the dense kernel).

    The one-shot functional form. Given raw packed references it lays them
    out on every call (a full pass over the database: at N = 10^5 that cost
    more than the search itself); for repeated queries build the index once
    (:meth:`DenseIndex.build`, :meth:`flash_jax.HybridIndex.build`, or
    :meth:`flash_jax.ReferenceDatabase.index`) and call its ``search``.

    Args:
      queries: uint32 ``(n_query, n_words)`` packed query frames.
      refs: uint32 ``(n_ref, n_words)`` packed references, or a
        :class:`DenseIndex` from :func:`prepare_refs` (reuse it across calls
        to skip the layout pass).
      rac: apply Reference Activity Compensation (default True).
      k: None for the single best match; an int for the ``k`` best in rank
        order (costs ``k`` selection passes per chunk).
      query_batch: queries per compiled call; the last batch is padded. Blocks
        of 8 or more queries use the queries-in-lanes layout (padded to a
        multiple of 16).
      ref_chunk: references per scan step (power of two; ignored when
        ``refs`` is already prepared).
      frame_size: the queries' ``(width, height)`` when known; ValueError if
        the index knows another one. Independently, an index that knows its
        frame size rejects queries with padding bits set (bits past ``W *
        H``); a raw array carries only its word count, see
        :mod:`flash_jax.search.checks`.

    Returns:
      ``(indices, scores)``: int32 and float32, shape ``(n_query,)`` (or
      ``(n_query, k)``), ``indices[query]`` into the references. Scores
      are ``S_w`` (``S`` without RAC). An empty query scores 0 everywhere and
      gets index 0 (ties -> lowest index).

    Raises:
      TypeError: non-uint32 input, ``rac`` not a bool, non-integer
        ``k``/``query_batch``/``ref_chunk``.
      ValueError: wrong ndim, different word counts or frame sizes, padding
        bits set, empty database, ``k`` larger than the database, invalid
        batch/chunk sizes.
    """
    queries, prepared, rac, k_checked, query_batch = _checked(
        queries, refs, rac=rac, k=k, query_batch=query_batch, ref_chunk=ref_chunk,
        frame_size=frame_size,
    )  # fmt: skip
    n_query = queries.shape[0]
    out_shape = (n_query,) if k is None else (n_query, k_checked)
    if n_query == 0:
        return jnp.zeros(out_shape, jnp.int32), jnp.zeros(out_shape, jnp.float32)
    wide = ranking.needs_wide(prepared.n_words * 32)
    blocks, lanes = _batches(queries, query_batch)
    indices, scores = [], []
    for _, valid, block in blocks:
        idx, score = _search(block, prepared, rac=rac, top_k=k_checked, wide=wide, lanes=lanes)
        if valid < block.shape[0]:
            idx, score = idx[:valid], score[:valid]
        indices.append(idx)
        scores.append(score)
    if len(indices) == 1:  # the common case: no copy
        indices, scores = indices[0], scores[0]
    else:
        indices, scores = jnp.concatenate(indices), jnp.concatenate(scores)
    if indices.shape != out_shape:  # k=1 given explicitly: (n_query, 1)
        indices, scores = indices.reshape(out_shape), scores.reshape(out_shape)
    return indices, scores


# --------------------------------------------------------------------------- small problems

_DENSE_LIMIT = 1 << 26


def flash_overlaps(queries, refs) -> np.ndarray:
    """All overlaps ``S[q, r] = popcount(Q_q AND R_r)``: int32 ``(n_query, n_ref)``.

    For small problems, tests and plots (memory O(n_query * n_ref * n_words)
    inside one step is avoided by looping over queries); use
    :func:`flash_match` for search.
    """
    queries = np.asarray(check_packed("queries", queries))
    refs = np.asarray(check_packed("refs", refs))
    check_same_words(queries.shape[1], refs.shape[1], "the references have")
    if queries.shape[0] * refs.shape[0] > _DENSE_LIMIT:
        raise ValueError(
            f"{queries.shape[0]} x {refs.shape[0]} scores is too large for a dense matrix; "
            "use flash_match"
        )
    if queries.shape[0] == 0 or refs.shape[0] == 0:
        return np.zeros((queries.shape[0], refs.shape[0]), np.int32)
    return np.asarray(_overlap_matrix(jnp.asarray(queries), jnp.asarray(refs)))


@jax.jit
def _overlap_matrix(queries, refs):
    rows = refs.T[None]  # one row of all references: (1, n_words, n_ref)
    return _flat_overlaps(jax.vmap(_overlaps_refs_in_lanes, (0, None))(queries, rows), lanes=False)


def flash_scores(queries, refs, *, rac: bool = True) -> np.ndarray:
    """All Flash scores ``scores[q, r]`` as float64 ``(n_query, n_ref)`` (higher is better).

    ``S_w = |Q| * S / max(|R|, |Q|)`` with RAC, ``S`` without. For small
    problems, tests and plots; float64 is exact enough to rank (distinct
    fractions with denominators <= 2**17 never round to the same float64).
    """
    overlaps = flash_overlaps(queries, refs).astype(np.float64)
    if not rac:
        return overlaps
    q = np.bitwise_count(np.asarray(queries)).sum(axis=1).astype(np.float64)
    r = np.bitwise_count(np.asarray(refs)).sum(axis=1).astype(np.float64)
    denom = np.maximum(np.maximum(r[None, :], q[:, None]), 1.0)
    return q[:, None] * overlaps / denom


def compile_count() -> int:
    """How many times the dense kernel's programs have been traced (compiled) so far."""
    return int(_TRACE_COUNT["search"])
