"""The Flash kernel: popcount overlaps, Reference Activity Compensation, argmax.

For a query ``Q`` and a reference ``R`` (packed binary frames, see
:mod:`flash_jax.bits`):

* overlap ``S = popcount(Q AND R)`` (summed over words);
* RAC weight ``w = |Q| / |R|`` if ``|R| > |Q|`` else 1, score ``S_w = w * S``
  (method.md section 3); equivalently ``S_w = |Q| * S / max(|R|, |Q|)``, so for
  one query the ranking is that of ``S / max(|R|, |Q|)``;
* without RAC the ranking is that of ``S``.

Scores are **higher is better**; matrices are ``scores[query, ref]``.

Exactness: ranking never goes through a float. Two candidates are compared by
integer cross-multiplication ``S1 * M2 > S2 * M1`` (``M = max(|R|, |Q|, 1)``),
with a 2-limb split when ``n_pixels**2`` would overflow int32, so the kernel
equals a rational (numpy ``Fraction``) reference bit for bit on every backend.
Ties go to the lowest reference index, also across chunk boundaries. The
returned *score* is ``S_w`` rounded to float32 (``S`` without RAC, exact).

Memory: the database is laid out once in word-major chunks
``(n_chunks, n_words, chunk)`` (:func:`prepare_refs`); a ``lax.scan`` over the
chunks carries each query's running best, so peak scratch is
O(query_batch x chunk), never O(n_query x n_ref x n_words). One compilation per
(query_batch, n_chunks, n_words, chunk, rac, top_k); a short last query batch
is padded and a database whose size is not a multiple of the chunk is masked,
so repeated calls never recompile.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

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


@dataclass(frozen=True)
class PreparedRefs:
    """A reference database laid out for :func:`flash_match` (device arrays).

    Attributes:
      words: uint32 ``(n_chunks, n_words, chunk)``, word-major chunks, zero-padded.
      popcounts: int32 ``(n_chunks, chunk)``, ``|R|`` per reference.
      n_refs: number of real references (the rest of the last chunk is padding).
    """

    words: jax.Array
    popcounts: jax.Array
    n_refs: int

    @property
    def n_words(self) -> int:
        return int(self.words.shape[1])

    @property
    def chunk(self) -> int:
        return int(self.words.shape[2])


def _check_packed(name: str, arr) -> jax.Array | np.ndarray:
    if not hasattr(arr, "dtype") or not hasattr(arr, "shape"):
        arr = np.asarray(arr)
    if arr.dtype != np.uint32:
        raise TypeError(
            f"{name} must be packed uint32 frames (see flash_jax.pack_frames), got dtype {arr.dtype}"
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


def prepare_refs(refs, *, ref_chunk: int = 2048) -> PreparedRefs:
    """Lay a packed database out for :func:`flash_match` (once; reuse it).

    Args:
      refs: uint32 ``(n_ref, n_words)`` packed reference frames.
      ref_chunk: references per scan step, a power of two (default 2048:
        the best size measured on CPU; memory per step is
        ``query_batch * ref_chunk * 4`` bytes).

    Returns:
      A :class:`PreparedRefs` on the default device.
    """
    refs = _check_packed("refs", refs)
    if refs.shape[0] == 0:
        raise ValueError("the reference database is empty")
    if not isinstance(ref_chunk, int | np.integer) or ref_chunk < 1 or ref_chunk & (ref_chunk - 1):
        raise ValueError(f"ref_chunk must be a positive power of two, got {ref_chunk!r}")
    ref_chunk = int(min(ref_chunk, _next_pow2(refs.shape[0])))
    n_refs, n_words = refs.shape
    n_chunks = -(-n_refs // ref_chunk)
    words, pops = _layout(jnp.asarray(refs), n_chunks=n_chunks, chunk=ref_chunk)
    return PreparedRefs(words=words, popcounts=pops, n_refs=int(n_refs))


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


@functools.partial(jax.jit, static_argnames=("n_chunks", "chunk"))
def _layout(refs, *, n_chunks, chunk):
    n_refs, n_words = refs.shape
    padded = jnp.zeros((n_chunks * chunk, n_words), jnp.uint32).at[:n_refs].set(refs)
    pops = jnp.sum(lax.population_count(padded), axis=1, dtype=jnp.int32)
    words = padded.reshape(n_chunks, chunk, n_words).transpose(0, 2, 1)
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
    """The k best candidates in rank order, each ``(k,)``; removes winners round by round."""
    s, m, i = cand
    picked = []
    for _ in range(k):
        best = _tree_best((s, m, i), wide=wide)
        picked.append(best)
        s = jnp.where(i == best[2], -1, s)
    return tuple(jnp.stack(field) for field in zip(*picked, strict=True))


def _pad_pow2(cand):
    n = cand[0].shape[-1]
    extra = _next_pow2(n) - n
    if extra == 0:
        return cand
    fill = (-1, 1, _INVALID_INDEX)
    return tuple(
        jnp.concatenate([x, jnp.full((extra,), f, x.dtype)]) for x, f in zip(cand, fill, strict=True)
    )


# --------------------------------------------------------------------------- the kernel


def _query_overlaps(q, chunk_words):
    """``S`` of one query ``q (n_words,)`` against a chunk ``(n_words, chunk)`` -> int32 (chunk,).

    The word sum is an unrolled chain of elementwise adds over word-major rows,
    which XLA compiles to one vectorised popcount loop (perf-notes.md, item 1).
    """
    acc = lax.population_count(q[0] & chunk_words[0])
    for w in range(1, chunk_words.shape[0]):
        acc = acc + lax.population_count(q[w] & chunk_words[w])
    return acc.astype(jnp.int32)


def _query_search(q, ref_words, ref_pops, n_refs, *, rac: bool, top_k: int, wide: bool):
    """Running top-k of one query over all chunks: ``(idx, score)`` each ``()`` or ``(top_k,)``.

    The scan is software-pipelined: step ``c`` computes the overlaps of chunk
    ``c`` into the carry and reduces those of chunk ``c - 1``. Reducing the
    overlaps in the step that computes them lets XLA fuse the popcount chain
    into every consumer of the reduction (recomputing it many times over,
    ~50x slower, perf-notes.md items 2 and 4).
    """
    q_pop = jnp.sum(lax.population_count(q), dtype=jnp.int32)
    chunk = ref_words.shape[2]
    lane = jnp.arange(chunk, dtype=jnp.int32)

    def reduce(best, s, m, idx):
        s = jnp.where(idx < n_refs, s, -1)
        if top_k == 1:
            new = _tree_best((s, m, idx), wide=wide)
            keep = _better(best, new, wide=wide)
            return tuple(jnp.where(keep, x, y) for x, y in zip(best, new, strict=True))
        new = _top_k((s, m, idx), top_k, wide=wide)
        merged = _pad_pow2(tuple(jnp.concatenate([x, y]) for x, y in zip(best, new, strict=True)))
        return _top_k(merged, top_k, wide=wide)

    def weights(pops):
        if rac:
            return jnp.maximum(jnp.maximum(pops, q_pop), 1)
        return jnp.ones_like(pops)

    def step(carry, xs):
        best, prev_s, prev_m, prev_idx = carry
        words, pops, c = xs
        s = _query_overlaps(q, words)
        best = reduce(best, prev_s, prev_m, prev_idx)
        return (best, s, weights(pops), c * chunk + lane), None

    shape = () if top_k == 1 else (top_k,)
    best0 = (
        jnp.full(shape, -1, jnp.int32),
        jnp.ones(shape, jnp.int32),
        jnp.full(shape, _INVALID_INDEX, jnp.int32),
    )
    # chunk "-1": all invalid (index past n_refs), so the first reduction is a no-op.
    init = (best0, jnp.full((chunk,), -1, jnp.int32), jnp.ones((chunk,), jnp.int32),
            jnp.full((chunk,), _INVALID_INDEX, jnp.int32))
    xs = (ref_words, ref_pops, jnp.arange(ref_words.shape[0], dtype=jnp.int32))
    (best, last_s, last_m, last_idx), _ = lax.scan(step, init, xs)
    s, m, idx = reduce(best, last_s, last_m, last_idx)
    score = s.astype(jnp.float32)
    if rac:
        score = q_pop.astype(jnp.float32) * score / m.astype(jnp.float32)
    return idx, score


@functools.partial(jax.jit, static_argnames=("rac", "top_k", "wide"))
def _search(queries, ref_words, ref_pops, n_refs, *, rac, top_k, wide):
    _TRACE_COUNT["search"] += 1  # runs at trace time only: counts compilations
    per_query = functools.partial(
        _query_search, ref_words=ref_words, ref_pops=ref_pops, n_refs=n_refs,
        rac=rac, top_k=top_k, wide=wide,
    )
    return jax.vmap(per_query)(queries)


def flash_match(
    queries,
    refs,
    *,
    rac: bool = True,
    top_k: int | None = None,
    query_batch: int = 256,
    ref_chunk: int = 2048,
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
      query_batch: queries per compiled call; the last batch is padded.
      ref_chunk: references per scan step (power of two; ignored when
        ``refs`` is already prepared).

    Returns:
      ``(indices, scores)``: int32 and float32, shape ``(n_query,)`` (or
      ``(n_query, top_k)``). Scores are ``S_w`` (``S`` without RAC). An empty
      query scores 0 everywhere and gets index 0 (ties -> lowest index).

    Raises:
      TypeError: non-uint32 input.
      ValueError: wrong ndim, different word counts, empty database,
        ``top_k`` larger than the database, invalid batch/chunk sizes.
    """
    queries = _check_packed("queries", queries)
    prepared = refs if isinstance(refs, PreparedRefs) else prepare_refs(refs, ref_chunk=ref_chunk)
    if queries.shape[1] != prepared.n_words:
        raise ValueError(
            f"queries have {queries.shape[1]} words per frame but the references have "
            f"{prepared.n_words}: they were built with different frame sizes"
        )
    k = 1 if top_k is None else top_k
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise ValueError(f"top_k must be a positive integer or None, got {top_k!r}")
    if k > prepared.n_refs:
        raise ValueError(f"top_k={k} exceeds the database size {prepared.n_refs}")
    if isinstance(query_batch, bool) or not isinstance(query_batch, int | np.integer) or query_batch < 1:
        raise ValueError(f"query_batch must be a positive integer, got {query_batch!r}")
    n_query = queries.shape[0]
    out_shape = (n_query,) if top_k is None else (n_query, k)
    if n_query == 0:
        return jnp.zeros(out_shape, jnp.int32), jnp.zeros(out_shape, jnp.float32)
    batch = int(min(query_batch, n_query))
    wide = prepared.n_words * 32 > _SMALL_PRODUCTS
    n_refs = jnp.int32(prepared.n_refs)
    indices, scores = [], []
    for start in range(0, n_query, batch):
        block = jnp.asarray(queries[start : start + batch])
        valid = block.shape[0]
        if valid < batch:
            block = jnp.concatenate([block, jnp.zeros((batch - valid, block.shape[1]), jnp.uint32)])
        idx, score = _search(
            block, prepared.words, prepared.popcounts, n_refs, rac=rac, top_k=int(k), wide=wide
        )
        indices.append(idx[:valid])
        scores.append(score[:valid])
    indices = jnp.concatenate(indices).reshape(out_shape)
    scores = jnp.concatenate(scores).reshape(out_shape)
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
    if queries.shape[1] != refs.shape[1]:
        raise ValueError(
            f"queries have {queries.shape[1]} words per frame but the references have "
            f"{refs.shape[1]}: they were built with different frame sizes"
        )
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
    return jax.vmap(lambda q: _query_overlaps(q, refs.T))(queries)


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
