"""An exact transposed (bit-sliced) index for sparse, sub-millisecond queries.

Layout. The dense kernel (:mod:`flash_jax.search`) stores one packed frame per
reference. Here the database is transposed to **one bit-row per pixel**:
``rows[p, w]`` is a uint32 word whose bit ``j`` (LSB = bit 0) is set when
reference ``32 * w + j`` has pixel ``p`` active. Pixels are numbered as in
:mod:`flash_jax.bits` (pixel ``(y, x)`` is ``p = y * W + x``, i.e. bit
``p % 32`` of word ``p // 32`` of a packed frame). One extra all-zero row
(``rows[n_pixels]``) pads queries to a bucket size. References are padded with
zero columns to a whole number of chunks.

Algorithm (per query, chunk by chunk over the references):

1. the query's ``k`` active pixels are found on the host and padded with the
   zero row to a bucket size (15, 30, 45, 60, 90, 120, 180, 240 rows, then 480, 960, ...)
   so that a new ``k`` in the same bucket never recompiles;
2. the ``k`` bit-rows of a chunk are read (one dynamic slice per row, fused)
   and counted *vertically* with SWAR counters: groups of 15 rows are summed
   into 4-bit counters (``(x >> s) & 0x11111111``, ``s = 0..3``: 3 ops per row
   per lane word, 8 references per op), the groups' even and odd nibbles are
   then added into 8-bit counters (up to 240 rows; larger buckets add blocks
   of 120 rows in int32). This gives ``S = |Q AND R|`` per reference, in a
   fixed permuted *position order* (position ``32 w + 4 s + b`` = reference
   ``32 w + 8 b + s``; popcounts are stored in that order);
   a carry-save (bit-plane) adder tree was tried first: XLA:CPU computes each
   output bit-plane in its own fusion and recomputes the shared tree per plane
   and per decoded reference (measured 3-10x slower than the SWAR counters);
3. without RAC: max of ``S`` and the lowest reference index attaining it;
4. with RAC, ranking by ``S / max(|R|, |Q|, 1)`` exactly, as in
   :func:`flash_jax.flash_match`: a float32 filter ``fl(S * fl(1 / max(|R|,
   |Q|, 1)))`` (at most ~2 ulp from the exact fraction, so every exact
   maximiser lies within the filter's relative slack of ``2**-20`` of the
   maximum), then integer cross-multiplication among the candidates
   (:func:`flash_jax.search._compare`) when there are several. Chunk winners
   merge into the running best with the same exact comparison; ties go to the
   lowest reference index, also across chunks. Padding references have
   ``S = 0`` and a higher index than every real one, so they never win.

The returned score is ``S_w = |Q| * S / max(|R|, |Q|)`` as float32 (``S``
without RAC), bit for bit what :func:`flash_jax.flash_match` returns, and the
indices are identical. An empty query scores 0 everywhere and gets index 0.

Cost. A query reads ``k`` rows of ``ceil(N / 32)`` words: O(k * N / 32) words
and ~12 ops per word per row (8 references per op), plus O(N) for the
ranking; the dense kernel reads O(n_words * N) words (175 words per 86x65
frame). The transposed index wins for sparse queries (sub-ms windows: tens of
active pixels); the dense kernel wins for dense queries and for large batches
(where its queries-in-lanes layout shares each database load between queries).
``experiments/transposed_vs_dense.py`` measures the crossover. Queries with
many active pixels still work here (bigger buckets, exact), only slower; the
index does not fall back to the dense kernel on its own (it does not hold the
dense layout: callers who need both build both, and pick per batch).

Memory: the rows take ``(n_pixels + 1) * ceil(N / 32) * 4`` bytes, the same as
the packed database; peak scratch per query is O(k * chunk / 32) words.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._chunks import check_chunk, next_pow2
from .search import _better, _compare
from .search import _check_packed as _check_packed_dense

__all__ = ["TransposedIndex", "build_transposed_index", "transposed_match"]

_TRACE_COUNT = {"match": 0}
_SMALL_PRODUCTS = 46340  # n_pixels up to this: S1 * M2 fits int32
_SLACK = 2.0**-20  # relative width of the float32 candidate filter
_INVALID_INDEX = np.iinfo(np.int32).max
_BUILD_BLOCK = 8192  # references transposed per numpy step while building
_CPU_OPTIONS = {"xla_cpu_prefer_vector_width": 512}


@dataclass(frozen=True)
class TransposedIndex:
    """A reference database as one bit-row per pixel (device arrays).

    Attributes:
      rows: uint32 ``(n_pixels + 1, n_chunks * chunk // 32)``; bit ``j`` of
        ``rows[p, w]`` is pixel ``p`` of reference ``32 * w + j``; the last row
        is all zero (bucket padding), so are the columns past ``n_refs``.
      popcounts: int32 ``(n_chunks * chunk,)``, ``|R|`` per reference (0 past
        ``n_refs``), in the kernel's position order (module docstring).
      inverse: float32 ``(n_chunks * chunk,)``, ``fl(1 / max(|R|, 1))``, same
        order (the RAC filter; exactness does not depend on it).
      n_refs: number of real references.
      frame_words: words per packed frame.
      n_pixels: pixels per frame (``W * H`` when built with ``frame_size``,
        else ``32 * frame_words``).
      chunk: references per scan step (a power of two, at least 32).
    """

    rows: jax.Array
    popcounts: jax.Array
    inverse: jax.Array
    n_refs: int
    frame_words: int
    n_pixels: int
    chunk: int

    @classmethod
    def build(cls, packed_refs, *, frame_size=None, ref_chunk: int = 65536) -> TransposedIndex:
        """Same as :func:`build_transposed_index`."""
        return build_transposed_index(packed_refs, frame_size=frame_size, ref_chunk=ref_chunk)

    @property
    def n_words(self) -> int:
        return int(self.frame_words)


def _check_packed(name: str, arr) -> np.ndarray:
    """The dense kernel's validation (dtype, shape, frame width), as a numpy array."""
    return np.asarray(_check_packed_dense(name, arr))


def _unpack(packed: np.ndarray) -> np.ndarray:
    """``uint32 (n, words)`` -> uint8 0/1 ``(n, 32 * words)``, bit order of bits.py."""
    little = np.ascontiguousarray(packed, dtype="<u4")
    return np.unpackbits(little.view(np.uint8), axis=1, bitorder="little")


def build_transposed_index(
    packed_refs, *, frame_size=None, ref_chunk: int = 65536
) -> TransposedIndex:
    """Transpose a packed database into a :class:`TransposedIndex` (once; reuse it).

    Args:
      packed_refs: uint32 ``(n_ref, n_words)`` packed reference frames.
      frame_size: optional ``(width, height)``; then only the ``W * H`` real
        pixels get a row, and padding bits must be zero. Without it every bit
        of a frame gets a row (``32 * n_words``), which is also exact.
      ref_chunk: references per scan step, a power of two >= 32 (default
        65536; capped at the database size rounded up to a power of two).

    Returns:
      A :class:`TransposedIndex` on the default device.

    Raises:
      TypeError: non-uint32 input.
      ValueError: wrong shape, empty database, word count not matching
        ``frame_size``, padding bits set, invalid ``ref_chunk``.
    """
    refs = _check_packed("packed_refs", packed_refs)
    n_refs, n_words = refs.shape
    if n_refs == 0:
        raise ValueError("the reference database is empty")
    ref_chunk = check_chunk(ref_chunk, minimum=32)
    if frame_size is None:
        n_pixels = 32 * n_words
    else:
        width, height = (int(v) for v in frame_size)
        n_pixels = width * height
        if -(-n_pixels // 32) != n_words:
            raise ValueError(
                f"packed_refs have {n_words} words per frame, but {width}x{height} frames "
                f"need {-(-n_pixels // 32)}"
            )
    chunk = int(min(ref_chunk, max(32, next_pow2(n_refs))))
    n_chunks = -(-n_refs // chunk)
    total_words = n_chunks * chunk // 32
    rows = np.zeros((n_pixels + 1, total_words), np.uint32)
    pops = np.zeros(total_words * 32, np.int32)
    for start in range(0, n_refs, _BUILD_BLOCK):
        block = refs[start : start + _BUILD_BLOCK]
        pad = -len(block) % 32
        if pad:
            block = np.concatenate([block, np.zeros((pad, n_words), np.uint32)])
        bits = _unpack(block)
        if bits[:, n_pixels:].any():
            raise ValueError(
                f"packed_refs have padding bits set past pixel {n_pixels} "
                f"(frame_size={frame_size}; corrupt data?)"
            )
        pops[start : start + len(block)] = bits.sum(axis=1, dtype=np.int32)
        planes = np.packbits(np.ascontiguousarray(bits[:, :n_pixels].T), axis=1, bitorder="little")
        w0 = start // 32
        rows[:n_pixels, w0 : w0 + len(block) // 32] = planes.view("<u4")
    # position order of the kernel: position 32 w + 4 s + b holds reference 32 w + 8 b + s
    pos = np.arange(len(pops))
    pops = pops[(pos & ~31) | ((pos & 3) << 3) | ((pos >> 2) & 7)]
    inverse = np.float32(1.0) / np.maximum(pops, 1).astype(np.float32)
    return TransposedIndex(
        rows=jnp.asarray(rows),
        popcounts=jnp.asarray(pops),
        inverse=jnp.asarray(inverse),
        n_refs=int(n_refs),
        frame_words=int(n_words),
        n_pixels=int(n_pixels),
        chunk=chunk,
    )


# --------------------------------------------------------------------------- vertical counting

_NIBBLE_ROWS = 15  # rows per 4-bit counter group (15 is the largest count a nibble holds)
_BYTE_GROUPS = 16  # nibble groups per byte counter (16 * 15 = 240 <= 255)
_LOOP_GROUPS = 8  # nibble groups per loop step for buckets above 240 rows
_GROUP_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16)  # then 32, 64, ... groups
_NIBBLE = 0x11111111
_LOW_NIBBLES = 0x0F0F0F0F


def _bucket(k: int) -> int:
    """Padded row count for a query with ``k`` active pixels (a multiple of 15)."""
    groups = -(-max(int(k), 1) // _NIBBLE_ROWS)
    for g in _GROUP_BUCKETS:
        if groups <= g:
            return g * _NIBBLE_ROWS
    return next_pow2(groups) * _NIBBLE_ROWS


def _nibble_counts(rows, ids, start, *, cw: int):
    """4-bit counters of up to 15 rows: uint32 ``(cw, 4)``.

    Element ``[w, s]`` holds, in nibble ``t``, how many of the rows ``ids`` have
    bit ``4 t + s`` of word ``start + w`` set (3 ops per row per element).
    """
    shifts = jnp.arange(4, dtype=jnp.uint32)
    acc = None
    for i in range(ids.shape[0]):
        x = lax.dynamic_slice(rows, (ids[i], start), (1, cw))[0]
        t = (x[:, None] >> shifts[None, :]) & jnp.uint32(_NIBBLE)
        acc = t if acc is None else acc + t
    return acc


def _byte_counts(rows, ids, start, *, cw: int):
    """8-bit counters of up to 240 rows: uint8 ``(cw, 8, 4)``, ``[w, s, b]`` = ref bit ``8 b + s``.

    Each group of 15 rows is counted in nibbles (one fusion per group, stacked
    and materialised: letting XLA fuse them into the byte stage duplicates the
    nibble sums per consumer), then even and odd nibbles are added into bytes.
    """
    groups = ids.shape[0] // _NIBBLE_ROWS
    nibbles = jnp.stack(
        [
            _nibble_counts(rows, ids[g * _NIBBLE_ROWS : (g + 1) * _NIBBLE_ROWS], start, cw=cw)
            for g in range(groups)
        ]
    )
    nibbles = lax.optimization_barrier(nibbles)  # (groups, cw, 4)
    low = jnp.sum(nibbles & jnp.uint32(_LOW_NIBBLES), axis=0, dtype=jnp.uint32)
    high = jnp.sum((nibbles >> 4) & jnp.uint32(_LOW_NIBBLES), axis=0, dtype=jnp.uint32)
    words = jnp.concatenate([low, high], axis=1)  # (cw, 8): lane s holds ref bits 8 b + s
    return lax.bitcast_convert_type(words, jnp.uint8)  # (cw, 8, 4), little-endian bytes


def _chunk_overlaps(rows, idx, start, *, cw: int):
    """Overlaps ``S`` of one query over one chunk, int32 ``(cw * 32,)`` in *position order*.

    Position ``p = 32 w + 4 s + b`` holds reference ``32 w + 8 b + s`` of the
    chunk (see :func:`_position_to_ref`).
    """
    if idx.shape[0] <= _BYTE_GROUPS * _NIBBLE_ROWS:
        return _byte_counts(rows, idx, start, cw=cw).astype(jnp.int32).reshape(-1)
    # more than 240 rows: blocks of 120 rows (smaller unrolled bodies compile faster),
    # byte counts of each block widened to int32 and summed
    block = _LOOP_GROUPS * _NIBBLE_ROWS

    def body(j, acc):
        ids = lax.dynamic_slice_in_dim(idx, j * block, block)
        return acc + _byte_counts(rows, ids, start, cw=cw).astype(jnp.int32).reshape(-1)

    first = _byte_counts(rows, idx[:block], start, cw=cw).astype(jnp.int32).reshape(-1)
    return lax.fori_loop(1, idx.shape[0] // block, body, first)


def _position_to_ref(p):
    """Chunk position ``32 w + 4 s + b`` -> local reference ``32 w + 8 b + s``."""
    return (p & ~31) | ((p & 3) << 3) | ((p >> 2) & 7)


def _ref_to_position(r):
    """Inverse of :func:`_position_to_ref`."""
    return (r & ~31) | ((r & 7) << 2) | ((r >> 3) & 3)


def _lanes_max(x):
    """``max(x)``: a column reduction over 16 lanes first (vectorises on CPU)."""
    return jnp.max(jnp.max(x.reshape(-1, 16), axis=0))


def _lanes_min(x):
    return jnp.min(jnp.min(x.reshape(-1, 16), axis=0))


def _exact_best(s, m, key, refs, *, wide: bool):
    """Lowest-index exact maximiser of ``s / m`` among the float32-filtered candidates.

    ``s, m, key`` are in position order, ``refs`` their local reference indices.
    Returns ``(s, m, local reference index)``.
    """
    n = s.shape[0]
    k_max = _lanes_max(key)
    cand = key >= k_max - k_max * jnp.float32(_SLACK)

    def pick(mask):
        r = jnp.minimum(_lanes_min(jnp.where(mask, refs, n)), n - 1)
        p = _ref_to_position(r)
        return r, s[p], m[p]

    def better_mask(s_c, m_c):
        gt, _ = _compare(s, m, s_c, m_c, wide=wide)
        return cand & gt

    def body(state):
        r, s_c, m_c = pick(state[3])
        return r, s_c, m_c, better_mask(s_c, m_c)

    r0, s0, m0 = pick(cand)

    def resolve(_):
        r, s_c, m_c, _ = lax.while_loop(
            lambda st: jnp.any(st[3]), body, (r0, s0, m0, better_mask(s0, m0))
        )
        return r, s_c, m_c

    # one candidate (the common case): it is the exact maximiser, skip the exact pass
    several = jnp.sum(cand.reshape(-1, 16).astype(jnp.int32), axis=0).sum() > 1
    r, s_c, m_c = lax.cond(several, resolve, lambda _: (r0, s0, m0), None)
    return s_c, m_c, r


def _one_query(idx, q_pop, rows, pops, inverse, *, cw: int, rac: bool, wide: bool):
    """Best ``(s, m, index)`` of one query: ``idx (bucket,)`` row ids, ``q_pop = |Q|``.

    ``pops`` and ``inverse`` are in position order (see :func:`_chunk_overlaps`).
    """
    chunk = cw * 32
    n_chunks = rows.shape[1] // cw
    q_m = jnp.maximum(q_pop, 1)
    inv_q = jnp.float32(1.0) / q_m.astype(jnp.float32)
    refs = _position_to_ref(jnp.arange(chunk, dtype=jnp.int32))

    def step(c, best):
        s = _chunk_overlaps(rows, idx, c * cw, cw=cw)
        base = c * chunk
        if rac:
            r_pop = lax.dynamic_slice_in_dim(pops, base, chunk)
            inv = jnp.minimum(lax.dynamic_slice_in_dim(inverse, base, chunk), inv_q)
            key = s.astype(jnp.float32) * inv
            m = jnp.maximum(r_pop, q_m)
            s_c, m_c, r_c = _exact_best(s, m, key, refs, wide=wide)
        else:
            s_c = _lanes_max(s)
            r_c = _lanes_min(jnp.where(s == s_c, refs, chunk))
            m_c = jnp.int32(1)
        new = (s_c, m_c, base + r_c)
        keep = _better(best, new, wide=wide)
        return tuple(jnp.where(keep, x, y) for x, y in zip(best, new, strict=True))

    best0 = (jnp.int32(-1), jnp.int32(1), jnp.int32(_INVALID_INDEX))
    return lax.fori_loop(0, n_chunks, step, best0)


def _match_impl(idx, q_pop, rows, pops, inverse, *, cw: int, rac: bool, wide: bool):
    """A block of queries: ``idx (n_q, bucket)``, ``q_pop (n_q,)`` -> ``(indices, scores)``."""
    _TRACE_COUNT["match"] += 1  # runs at trace time only: counts compilations
    one = functools.partial(_one_query, cw=cw, rac=rac, wide=wide)
    s, m, i = jax.vmap(one, (0, 0, None, None, None))(idx, q_pop, rows, pops, inverse)
    score = s.astype(jnp.float32)
    if rac:
        score = q_pop.astype(jnp.float32) * score / m.astype(jnp.float32)
    return i, score


_STATIC = ("cw", "rac", "wide")
_match_cpu = jax.jit(_match_impl, static_argnames=_STATIC, compiler_options=_CPU_OPTIONS)
_match_any = jax.jit(_match_impl, static_argnames=_STATIC)


def _kernel(index: TransposedIndex):
    platforms = {d.platform for d in index.rows.devices()}
    return _match_cpu if platforms == {"cpu"} else _match_any


# --------------------------------------------------------------------------- public entry


def transposed_match(
    queries_packed,
    index: TransposedIndex,
    *,
    rac: bool = True,
    top_k: int | None = None,
    query_batch: int = 64,
) -> tuple[jax.Array, jax.Array]:
    """Best reference for every query, via the transposed index (exact).

    Same semantics as :func:`flash_jax.flash_match`: identical indices and
    float32 scores (``S_w``, or ``S`` without RAC), ties -> lowest reference
    index, an empty query gets index 0 and score 0.

    Args:
      queries_packed: uint32 ``(n_query, n_words)`` packed query frames.
      index: a :class:`TransposedIndex` from :func:`build_transposed_index`.
      rac: apply Reference Activity Compensation (default True).
      top_k: must be None (top-k is not implemented for this layout; use
        :func:`flash_jax.flash_match`).
      query_batch: at most this many queries per compiled call. Queries are
        grouped by bucket (padded active-pixel count); a group's last block is
        padded to a power of two, so calls compile once per (bucket, block size).

    Returns:
      ``(indices, scores)``: int32 and float32 ``(n_query,)``,
      ``indices[query]`` into the references.

    Raises:
      TypeError: non-uint32 queries, or ``index`` not a TransposedIndex.
      NotImplementedError: ``top_k`` is not None.
      ValueError: wrong shape, word count different from the index's, padding
        bits set past ``index.n_pixels``, invalid ``query_batch``.
    """
    if not isinstance(index, TransposedIndex):
        raise TypeError(
            f"index must be a TransposedIndex (see build_transposed_index), got {type(index)}"
        )
    queries = _check_packed("queries_packed", queries_packed)
    if queries.shape[1] != index.frame_words:
        raise ValueError(
            f"queries have {queries.shape[1]} words per frame but the index was built "
            f"from frames of {index.frame_words} words: different frame sizes"
        )
    if top_k is not None:
        raise NotImplementedError(
            "transposed_match supports only the single best match (top_k=None); "
            "use flash_jax.flash_match for top-k"
        )
    if (
        isinstance(query_batch, bool)
        or not isinstance(query_batch, int | np.integer)
        or query_batch < 1
    ):
        raise ValueError(f"query_batch must be a positive integer, got {query_batch!r}")
    n_query = queries.shape[0]
    if n_query == 0:
        return jnp.zeros(0, jnp.int32), jnp.zeros(0, jnp.float32)
    spare = 32 * index.frame_words - index.n_pixels  # padding bits of the last word
    if spare and np.any(queries[:, -1] >> np.uint32(32 - spare)):
        raise ValueError(
            f"queries have bits set past pixel {index.n_pixels} (the index's frame size)"
        )
    q_pop = np.bitwise_count(queries).sum(axis=1, dtype=np.int32)
    q_rows, pixels = np.nonzero(_unpack(queries))
    buckets = np.array([_bucket(int(k)) for k in q_pop])
    kernel = _kernel(index)
    options = dict(cw=index.chunk // 32, rac=bool(rac), wide=index.n_pixels > _SMALL_PRODUCTS)
    # position of each active pixel within its query's list
    rank = np.arange(len(q_rows)) - np.searchsorted(q_rows, np.arange(n_query))[q_rows]
    pending = []
    for bucket in np.unique(buckets):
        members = np.flatnonzero(buckets == bucket)
        ids = np.full((n_query, int(bucket)), index.n_pixels, np.int32)
        mine = buckets[q_rows] == bucket
        ids[q_rows[mine], rank[mine]] = pixels[mine]
        ids = ids[members]
        for start in range(0, len(members), query_batch):
            block = members[start : start + query_batch]
            size = min(query_batch, next_pow2(len(block)))
            blk_ids, blk_pop = ids[start : start + query_batch], q_pop[block]
            if len(block) < size:
                fill = size - len(block)
                blk_ids = np.concatenate([blk_ids, np.full((fill, bucket), index.n_pixels)])
                blk_pop = np.concatenate([blk_pop, np.zeros(fill, np.int32)])
            res = kernel(
                blk_ids.astype(np.int32),
                blk_pop,
                index.rows,
                index.popcounts,
                index.inverse,
                **options,
            )
            pending.append((block, res))
    if len(pending) == 1 and len(pending[0][0]) == n_query:  # one block, queries in order
        i, s = pending[0][1]
        return i[:n_query], s[:n_query]
    out_idx = np.zeros(n_query, np.int32)
    out_score = np.zeros(n_query, np.float32)
    for block, (i, s) in pending:
        out_idx[block] = np.asarray(i)[: len(block)]
        out_score[block] = np.asarray(s)[: len(block)]
    return jnp.asarray(out_idx), jnp.asarray(out_score)
