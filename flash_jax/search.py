"""The Flash kernel: popcount overlaps, Reference Activity Compensation, argmax.

For a query ``Q`` and a reference ``R`` (packed binary frames, see
:mod:`flash_jax.bits`):

* overlap ``S = popcount(Q AND R)`` (summed over words);
* RAC weight ``w = |Q| / |R|`` if ``|R| > |Q|`` else 1, score ``S_w = w * S``
  (method.md section 3); equivalently ``S_w = |Q| * S / max(|R|, |Q|)``, so for
  one query the ranking is that of ``S / max(|R|, |Q|)``;
* without RAC the ranking is that of ``S``.

Scores are **higher is better**; matrices are ``scores[query, ref]``.

Exactness: the ranking is exact, ties go to the lowest reference index (also
across chunk boundaries), and the kernel equals a rational (``Fraction``)
reference bit for bit. Per chunk, a vectorised float32 pass finds
``k_max = max fl(S / M)`` (``M = max(|R|, |Q|, 1)``). IEEE division is
correctly rounded, hence monotone: ``S1/M1 > S2/M2`` implies
``fl(S1/M1) >= fl(S2/M2)``, so every exact maximiser has ``fl(S/M) = k_max``;
the kernel keeps the wider candidate set ``fl(S/M) >= k_max - |k_max| 2**-20``
(safe for any division error below ~2**-22). The winner among the candidates
is then found exactly with integer cross-multiplication ``S1 * M2 > S2 * M1``
(a 2-limb split when ``n_pixels**2`` would overflow int32): start from the
lowest-index candidate and, while some candidate is strictly better, move to
the lowest-index strictly better one. That ends on the lowest-index exact
maximiser and usually takes zero iterations. Without RAC, ``S`` is an integer
and the max / lowest-index pass is exact by itself. Chunk winners are merged
into the running best with the same exact comparison. The returned *score* is
``S_w`` rounded to float32 (``S`` without RAC, exact).

Layout and loops (see ``docs/perf-notes.md``): the database is laid out once
(:func:`prepare_refs`) in equal *blocks* of at most 65,536 references, one
device array each, and every block as ``(chunks, chunk // 16, n_words, 16)``
uint32: each row of 16 consecutive references is one 512-bit vector per word,
and a row's words sit within 11 KB, so the vectorised loop touches few pages.
A search is a Python loop over the blocks (one compiled call per block, the
running best carried from block to block; dispatch costs ~50 us a block).
Two compute layouts share the blocks:

* *references in lanes* (query blocks of fewer than 8 queries, the
  single-query case): per query, an unrolled chain of ``popcount(q[w] &
  row[w])`` adds over the words, 16 references per vector, over the whole
  block in one program of its own; XLA:CPU splits such a loop over the cores
  and it streams the database at the memory bandwidth (inside a scan it ran
  on one thread at ~40 %). A second program reduces the block's overlaps
  (O(query_batch x block) scratch, 256 KB per query);
* *queries in lanes* (8 or more queries): the block is padded to a multiple of
  16 and transposed to ``(query_blocks, n_words, 16)``; each database word is
  broadcast against 16 queries, so one database load serves 16 comparisons.
  A ``lax.scan`` over the chunks of the block keeps each chunk in cache while
  all queries see it. The scan is software-pipelined: step ``c`` computes the
  overlaps of chunk ``c`` into the carry and reduces those of chunk ``c - 1``
  (fusing the popcount chain into the reduction made XLA recompute it per
  consumer). Scratch is O(query_batch x chunk).

One compilation per (query_batch, block shape, rac, top_k, layout); a short
last query batch is padded and the blocks are equal (a partial last block is
masked), so repeated calls never recompile. On CPU the kernel is compiled
with ``xla_cpu_prefer_vector_width=512`` (512-bit vectors where the CPU has
them; a no-op elsewhere).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._chunks import check_chunk, check_positive, check_same_words, check_top_k, next_pow2
from ._compile import Compiled, on_cpu

__all__ = [
    "PreparedRefs",
    "flash_match",
    "flash_overlaps",
    "flash_scores",
    "prepare_refs",
]

_INVALID_INDEX = np.iinfo(np.int32).max
_SMALL_PRODUCTS = 46340  # n_pixels up to this: S1 * M2 fits int32
_MAX_PIXELS = 1 << 17  # the 2-limb comparison holds up to here (346x260 = 89,960)
_TRACE_COUNT = {"search": 0}
_ROW = 16  # references per layout row (one 512-bit vector of uint32)
_LANES = 16  # queries per lane block in the queries-in-lanes layout
_LANES_FROM = 8  # query blocks at least this large use the queries-in-lanes layout
_CANDIDATE_SLACK = 2.0**-20  # relative width of the float32 candidate filter
_UNROLL_WORDS = 256  # frames up to this many words unroll the whole word sum
_WORD_GROUP = 128  # wider frames: a fori_loop over groups of this many unrolled words
_BLOCK_REFS = 1 << 16  # default references per block (one kernel call each)


@dataclass(frozen=True)
class PreparedRefs:
    """A reference database laid out for :func:`flash_match` (device arrays).

    The database is cut into ``n_blocks`` blocks of ``block_refs`` references
    (the last one zero-padded); each block is one device array, and one
    kernel call searches one block.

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
    """

    blocks: tuple[jax.Array, ...]
    block_popcounts: tuple[jax.Array, ...]
    n_refs: int
    frame_words: int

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


def _check_packed(name: str, arr) -> jax.Array | np.ndarray:
    if not hasattr(arr, "dtype") or not hasattr(arr, "shape"):
        arr = np.asarray(arr)
    if arr.dtype != np.uint32:
        raise TypeError(
            f"{name} must be packed uint32 frames (see flash_jax.pack_frames), "
            f"got dtype {arr.dtype}"
        )
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (n, n_words), got {tuple(arr.shape)}")
    if arr.shape[1] == 0:
        raise ValueError(f"{name} has zero words per frame")
    if arr.shape[1] * 32 > _MAX_PIXELS:
        raise ValueError(
            f"{name} has {arr.shape[1]} words ({arr.shape[1] * 32} bits); at most "
            f"{_MAX_PIXELS} pixels per frame are supported"
        )
    return arr


def prepare_refs(refs, *, ref_chunk: int = 512, ref_block: int = _BLOCK_REFS) -> PreparedRefs:
    """Lay a packed database out for :func:`flash_match` (once; reuse it).

    Args:
      refs: uint32 ``(n_ref, n_words)`` packed reference frames (numpy or a
        JAX array; a numpy database is copied to the device block by block).
      ref_chunk: references per scan step of the batched kernel, a power of
        two (default 512, the best measured on CPU for 175-word frames; it is
        capped at the database size rounded up to a power of two; memory per
        step is ``query_batch * ref_chunk * 4`` bytes).
      ref_block: at most this many references per block, a power of two
        (default 65,536 = 46 MB of 175-word frames). One kernel call searches
        one block; the blocks are made equal (a whole number of chunks each),
        so all calls share one compilation. Queries in blocks of fewer than 8
        need ``query_batch * ref_block * 4`` bytes of scratch.

    Returns:
      A :class:`PreparedRefs` on the default device.

    Raises:
      TypeError: non-uint32 input.
      ValueError: wrong shape, empty database, invalid ``ref_chunk`` or
        ``ref_block``.
    """
    refs = _check_packed("refs", refs)
    if refs.shape[0] == 0:
        raise ValueError("the reference database is empty")
    ref_chunk = min(check_chunk(ref_chunk), next_pow2(refs.shape[0]))
    ref_block = check_chunk(ref_block, name="ref_block")
    n_refs, n_words = (int(x) for x in refs.shape)
    n_chunks = -(-n_refs // ref_chunk)
    most = max(1, ref_block // ref_chunk)  # chunks per block at most
    per_block = -(-n_chunks // -(-n_chunks // most))  # equal blocks, each <= most chunks
    size = per_block * ref_chunk
    blocks, pops = [], []
    for lo in range(0, n_refs, size):
        words, pop = _layout(jnp.asarray(refs[lo : lo + size]), n_chunks=per_block, chunk=ref_chunk)
        blocks.append(words)
        pops.append(pop)
    return PreparedRefs(
        blocks=tuple(blocks), block_popcounts=tuple(pops), n_refs=n_refs, frame_words=n_words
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


# --------------------------------------------------------------------------- exact ranking


def _compare(s1, m1, s2, m2, *, wide: bool):
    """``(s1/m1 > s2/m2, s1/m1 == s2/m2)`` exactly, for -1 <= s < 2**17, 1 <= m < 2**17."""
    if not wide:
        a, b = s1 * m2, s2 * m1
        return a > b, a == b
    # s1*m2 - s2*m1 = (s1*h2 - s2*h1) * 256 + (s1*l2 - s2*l1), each part fits int32.
    h1, l1 = m1 >> 8, m1 & 255
    h2, l2 = m2 >> 8, m2 & 255
    high = s1 * h2 - s2 * h1
    low = s1 * l2 - s2 * l1
    carry = high + (low >> 8)  # arithmetic shift: floor division by 256
    rest = low & 255
    return (carry > 0) | ((carry == 0) & (rest > 0)), (carry == 0) & (rest == 0)


def _better(a, b, *, wide: bool):
    """True where candidate ``a = (s, m, i)`` ranks before ``b`` (score, then lower index)."""
    gt, eq = _compare(a[0], a[1], b[0], b[1], wide=wide)
    return gt | (eq & (a[2] < b[2]))


def _tree_best(cand, *, wide: bool):
    """Best candidate along the last axis (length a power of two) by pairwise halving."""
    s, m, i = cand
    while s.shape[-1] > 1:
        h = s.shape[-1] // 2
        lo = (s[..., :h], m[..., :h], i[..., :h])
        hi = (s[..., h:], m[..., h:], i[..., h:])
        take_lo = _better(lo, hi, wide=wide)
        s, m, i = (jnp.where(take_lo, x, y) for x, y in zip(lo, hi, strict=True))
    return s[..., 0], m[..., 0], i[..., 0]


def _top_k(cand, k: int, *, wide: bool):
    """The k best candidates in rank order, each ``(k,)``; removes winners round by round.

    The rounds are a ``fori_loop`` (one traced body), so compile time does not
    grow with ``k``; unrolling them made ``top_k=20`` take about a minute to
    compile on CPU.
    """
    s, m, i = cand
    out = (
        jnp.full((k,), -1, jnp.int32),
        jnp.ones((k,), jnp.int32),
        jnp.full((k,), _INVALID_INDEX, jnp.int32),
    )

    def round_(r, state):
        s, out = state
        best = _tree_best((s, m, i), wide=wide)
        out = tuple(o.at[r].set(b) for o, b in zip(out, best, strict=True))
        return jnp.where(i == best[2], -1, s), out

    _, out = lax.fori_loop(0, k, round_, (s, out))
    return out


def _pad_pow2(cand):
    n = cand[0].shape[-1]
    extra = next_pow2(n) - n
    if extra == 0:
        return cand
    fill = (-1, 1, _INVALID_INDEX)
    return tuple(
        jnp.concatenate([x, jnp.full((extra,), f, x.dtype)])
        for x, f in zip(cand, fill, strict=True)
    )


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
    vectorised ``popcount`` loop, 16 references per vector (perf-notes.md item 1).
    """
    acc = lax.population_count(q[0] & rows[:, 0, :])
    for w in range(1, rows.shape[1]):
        acc = acc + lax.population_count(q[w] & rows[:, w, :])
    return acc


def _overlaps_queries_in_lanes(q_t, rows):
    """``S[ref, query]`` of a lane-blocked batch ``q_t (n_blocks, n_words, lanes)``.

    Each database word is broadcast against a block of queries (perf-notes.md
    item 6), references outermost so that a row of the database is loaded once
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
    before the carry made XLA compile the popcount loop ~7x slower.
    """
    if lanes:
        chunk, n_blocks, n_lanes = acc.shape
        return acc.astype(jnp.int32).reshape(chunk, n_blocks * n_lanes)
    n_q, n_rows, row = acc.shape
    return acc.astype(jnp.int32).reshape(n_q, n_rows * row)


# --------------------------------------------------------------------------- exact top-1


def _chunk_best(s, m, *, axis: int, rac: bool, wide: bool):
    """Exact best ``(s, m, local index)`` along ``axis`` (keepdims), ties -> lowest index.

    ``s`` is int32 with -1 for padding, ``m >= 1`` the RAC denominators (ignored
    without RAC). See the module docstring for why the float32 filter is exact.
    """
    n = s.shape[axis]
    iota = lax.broadcasted_iota(jnp.int32, s.shape, axis)
    if not rac:
        s_max = jnp.max(s, axis=axis, keepdims=True)
        i0 = jnp.min(jnp.where(s == s_max, iota, n), axis=axis, keepdims=True)
        return s_max, jnp.ones_like(s_max), i0
    key = s.astype(jnp.float32) / m.astype(jnp.float32)
    k_max = jnp.max(key, axis=axis, keepdims=True)
    cand = key >= k_max - jnp.abs(k_max) * jnp.float32(_CANDIDATE_SLACK)

    def pick(mask):
        i = jnp.min(jnp.where(mask, iota, n), axis=axis, keepdims=True)
        i = jnp.minimum(i, n - 1)
        return (
            i,
            jnp.take_along_axis(s, i, axis=axis, mode="clip"),
            jnp.take_along_axis(m, i, axis=axis, mode="clip"),
        )

    def strictly_better(s_c, m_c):
        gt, _ = _compare(s, m, s_c, m_c, wide=wide)
        return cand & gt

    i0, s0, m0 = pick(cand)

    def body(state):
        i, s_c, m_c, mask = state
        has = jnp.any(mask, axis=axis, keepdims=True)
        i_new, s_new, m_new = pick(mask)
        i = jnp.where(has, i_new, i)
        s_c = jnp.where(has, s_new, s_c)
        m_c = jnp.where(has, m_new, m_c)
        return i, s_c, m_c, strictly_better(s_c, m_c)

    i, s_c, m_c, _ = lax.while_loop(
        lambda state: jnp.any(state[3]), body, (i0, s0, m0, strictly_better(s0, m0))
    )
    return s_c, m_c, i


# --------------------------------------------------------------------------- the kernel


def _query_pops(queries):
    return jnp.sum(lax.population_count(queries), axis=1, dtype=jnp.int32)


def _pad_words(queries, width: int):
    """Zero words up to ``width`` (frames wider than ``_UNROLL_WORDS`` are padded)."""
    extra = width - queries.shape[1]
    return jnp.pad(queries, ((0, 0), (0, extra))) if extra else queries


def _initial_best(n_q: int, top_k: int):
    """The running best before any reference: score -1, index past every reference."""
    shape = (n_q,) if top_k == 1 else (n_q, top_k)
    return (
        jnp.full(shape, -1, jnp.int32),
        jnp.ones(shape, jnp.int32),
        jnp.full(shape, _INVALID_INDEX, jnp.int32),
    )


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
        s_c, m_c, i_c = (x.reshape(n_q) for x in _chunk_best(s, m, axis=axis, rac=rac, wide=wide))
        i_c = jnp.where(s_c >= 0, base + i_c, _INVALID_INDEX)
        new = (s_c, m_c, i_c)
        keep = _better(best, new, wide=wide)
        return tuple(jnp.where(keep, x, y) for x, y in zip(best, new, strict=True))
    if axis == 0:
        s, m = s.T, m.T
    idx = jnp.broadcast_to((base + lane)[None, :], s.shape)
    merge = functools.partial(_merge_top_k, k=top_k, wide=wide)
    return jax.vmap(merge)(best, (s, m, idx))


def _merge_top_k(best, cand, *, k: int, wide: bool):
    """One query's running top-k ``best`` (each ``(k,)``) merged with a chunk's candidates."""
    new = _top_k(_pad_pow2(cand), k, wide=wide)
    merged = _pad_pow2(tuple(jnp.concatenate([x, y]) for x, y in zip(best, new, strict=True)))
    return _top_k(merged, k, wide=wide)


def _finish(best, q_pop, *, rac, top_k):
    """``(idx, score)`` of the running best: the score is ``S_w`` (``S`` without RAC)."""
    s, m, idx = best
    score = s.astype(jnp.float32)
    if rac:
        q_f = q_pop.astype(jnp.float32)
        score = (q_f if top_k == 1 else q_f[:, None]) * score / m.astype(jnp.float32)
    return idx, score


def _scan_block(queries, ref_words, ref_pops, start, n_refs, best, *, rac, top_k, wide, lanes):
    """The running ``best`` of a query block merged with one block of references.

    ``ref_words``/``ref_pops`` are one block of the :class:`PreparedRefs`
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
        q_t = queries.reshape(n_q // _LANES, _LANES, n_words).transpose(0, 2, 1)
        overlaps = lambda rows: _word_groups(_overlaps_queries_in_lanes, q_t, rows, q_axis=1)  # noqa: E731
        acc_shape = (chunk, n_q // _LANES, _LANES)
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
        jnp.int32(_INVALID_INDEX - chunk),
    )
    xs = (ref_words, ref_pops, jnp.arange(ref_words.shape[0], dtype=jnp.int32))
    (best, last_acc, last_pops, last_base), _ = lax.scan(step, init, xs)
    return reduce(best, last_acc, last_pops, last_base)


def _search_impl(queries, ref_words, ref_pops, n_refs, *, rac, top_k, wide, lanes):
    """``(idx, score)`` of a query block over one laid-out block (the sharded kernel's shard)."""
    _TRACE_COUNT["search"] += 1  # runs at trace time only: counts compilations
    best = _initial_best(queries.shape[0], top_k)
    best = _scan_block(
        queries, ref_words, ref_pops, 0, n_refs, best, rac=rac, top_k=top_k, wide=wide, lanes=lanes
    )
    return _finish(best, _query_pops(queries), rac=rac, top_k=top_k)


def _scan_step(queries, ref_words, ref_pops, start, n_refs, best, **options):
    _TRACE_COUNT["search"] += 1  # runs at trace time only: counts compilations
    return _scan_block(queries, ref_words, ref_pops, start, n_refs, best, lanes=True, **options)


def _block_overlaps(queries, ref_words):
    """uint32 ``(n_q, n_rows, row)`` overlaps of few queries with a whole block, in one loop.

    A separate computation on purpose: as the only operation of its program,
    XLA:CPU splits this loop over the cores and it runs at the memory
    bandwidth (~2.5x the same loop inside a scan, which runs on one thread).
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


def _block_finish(best, queries, *, rac, top_k):
    return _finish(best, _query_pops(queries), rac=rac, top_k=top_k)


_OPTIONS = ("rac", "top_k", "wide")
_scan_kernel = Compiled(_scan_step, _OPTIONS)
_overlaps_kernel = Compiled(_block_overlaps)
_reduce_kernel = Compiled(_block_reduce, _OPTIONS)
_finish_kernel = Compiled(_block_finish, ("rac", "top_k"))
_initial_kernel = jax.jit(_initial_best, static_argnums=(0, 1))


def _search(block, prepared: PreparedRefs, *, rac: bool, top_k: int, wide: bool, lanes: bool):
    """``(idx, score)`` of one padded query block over every block of ``prepared``."""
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
    return _finish_kernel(best, block, rac=rac, top_k=top_k, on_cpu=cpu)


def flash_match(
    queries,
    refs,
    *,
    rac: bool = True,
    top_k: int | None = None,
    query_batch: int = 256,
    ref_chunk: int = 512,
) -> tuple[jax.Array, jax.Array]:
    """Best reference(s) for every query, over the whole database.

    Args:
      queries: uint32 ``(n_query, n_words)`` packed query frames.
      refs: uint32 ``(n_ref, n_words)`` packed references, or a
        :class:`PreparedRefs` from :func:`prepare_refs` (reuse it across calls
        to skip the layout pass).
      rac: apply Reference Activity Compensation (default True).
      top_k: None for the single best match; an int for the ``top_k`` best in
        rank order (costs ``top_k`` selection passes per chunk).
      query_batch: queries per compiled call; the last batch is padded. Blocks
        of 8 or more queries use the queries-in-lanes layout (padded to a
        multiple of 16).
      ref_chunk: references per scan step (power of two; ignored when
        ``refs`` is already prepared).

    Returns:
      ``(indices, scores)``: int32 and float32, shape ``(n_query,)`` (or
      ``(n_query, top_k)``), ``indices[query]`` into the references. Scores
      are ``S_w`` (``S`` without RAC). An empty query scores 0 everywhere and
      gets index 0 (ties -> lowest index).

    Raises:
      TypeError: non-uint32 input.
      ValueError: wrong ndim, different word counts, empty database,
        ``top_k`` larger than the database, invalid batch/chunk sizes.
    """
    queries = _check_packed("queries", queries)
    prepared = refs if isinstance(refs, PreparedRefs) else prepare_refs(refs, ref_chunk=ref_chunk)
    check_same_words(queries.shape[1], prepared.n_words, "the references have")
    k = check_top_k(top_k, prepared.n_refs)
    query_batch = check_positive("query_batch", query_batch)
    n_query = queries.shape[0]
    out_shape = (n_query,) if top_k is None else (n_query, k)
    if n_query == 0:
        return jnp.zeros(out_shape, jnp.int32), jnp.zeros(out_shape, jnp.float32)
    batch = int(min(query_batch, n_query))
    lanes = batch >= _LANES_FROM
    if lanes:
        batch = -(-batch // _LANES) * _LANES
    wide = prepared.n_words * 32 > _SMALL_PRODUCTS
    indices, scores = [], []
    for start in range(0, n_query, batch):
        block = queries[start : start + batch]
        valid = block.shape[0]
        if valid < batch:
            pad = np.pad if isinstance(block, np.ndarray) else jnp.pad
            block = pad(block, ((0, batch - valid), (0, 0)))
        idx, score = _search(
            jnp.asarray(block), prepared, rac=rac, top_k=int(k), wide=wide, lanes=lanes
        )
        if valid < batch:
            idx, score = idx[:valid], score[:valid]
        indices.append(idx)
        scores.append(score)
    if len(indices) == 1:  # the common case: no copy
        indices, scores = indices[0], scores[0]
    else:
        indices, scores = jnp.concatenate(indices), jnp.concatenate(scores)
    if indices.shape != out_shape:  # top_k=1 given explicitly: (n_query, 1)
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
    queries = np.asarray(_check_packed("queries", queries))
    refs = np.asarray(_check_packed("refs", refs))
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
