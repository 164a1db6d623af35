"""An exact transposed (bit-sliced) index for sparse, sub-millisecond queries.

Layout. The dense kernel (:mod:`flash_jax.search`) stores one packed frame per
reference. Here the database is transposed to **one bit-row per pixel**: bit
``j`` of word ``w`` of row ``p`` is set when reference ``32 * w + j`` has pixel
``p`` active. Pixels are numbered as in :mod:`flash_jax.bits` (pixel ``(y, x)``
is ``p = y * W + x``, i.e. bit ``p % 32`` of word ``p // 32`` of a packed
frame). One extra all-zero row (row ``n_pixels``) pads queries to a bucket
size. The references are cut into equal *blocks* (a power of two, at least 512
references, default 2**21); each block is one device array ``(n_pixels + 1,
J, 16)`` uint32 (``J = block / 512``: 16 words = one 512-bit vector per row
segment), zero-padded past the last reference.

Algorithm, per query and block: one XLA program counts and folds the
filter's segment maxima (its elementwise passes are split over the CPU
cores), then the exact ranking runs on the host (CPU indexes, the default
there) or as a second XLA program (any backend; ``host_ranking=False``):

1. the query's ``k`` active pixels are found on the host and padded with the
   zero row to a bucket size (15, 30, 45, 60, 90, 120, 180, 240 rows, then 480,
   960, ...) so that a new ``k`` in the same bucket never recompiles;
2. *counting*: the ``k`` bit-rows are counted vertically with SWAR counters.
   Groups of 15 rows are summed into 4-bit counters (``(x >> s) & 0x11111111``,
   ``s = 0..3``: 3 ops per row per word, 8 references per op); the groups' even
   and odd nibbles are then added into 8-bit counters (buckets up to 240
   rows; larger buckets sum blocks of 240 rows in int32). This gives ``S = |Q
   AND R|`` for every reference as 32 *slices* of shape ``(J, 16)``, slice
   ``q = 16 h + 4 y + s`` holding reference ``32 (16 j + l) + 4 (2 y + h) +
   s`` at ``[j, l]`` (the *position order*; popcounts are stored in it).
   For the filter alone (host ranking, buckets up to 60 rows) the slices are
   summed straight from the nibble groups: XLA:CPU ran the byte stage as a
   slow loop of its own (the filter program took 0.66 ms instead of 0.38 at
   1.3x10^6 references, ``experiments/transposed_profile.py``). A bucket of one
   group gets a second group of zero rows (alone, XLA fused it into every
   slice: 2.7 ms instead of 0.43 without RAC).
   A carry-save (bit-plane) adder tree was tried first: XLA:CPU computed each
   output bit-plane in its own fusion and recomputed the shared tree per plane
   (3-10x slower than the SWAR counters);
3. *ranking*. The counting program also folds a float filter key into its
   maximum per *segment* of 512 references (one ``j``), by elementwise chains
   over the 32 slices and 16 lanes (XLA:CPU's own reductions, fused with such
   loops, ran several times slower). The key is ``S`` without RAC (exact in
   float32) and ``S * min(fl16(1024 / max(|R|, 1)), 1024 / max(|Q|, 1))``
   with RAC (relative error below ``2**-10``, so every exact maximiser of ``S
   / max(|R|, |Q|, 1)`` has ``key >= k_max (1 - 2**-8)``); the segments
   whose maximum reaches that threshold hold every candidate.

   *Host ranking* (CPU): the host reads the maxima, recounts the references
   of the candidate segments from the bit-rows (a zero-copy view) and ranks
   them in float64, which is exact for these fractions (ties to the lowest
   index); without RAC the filter is ``S`` itself and only the first
   candidate segment is ranked. This avoids the device ranking program's
   per-op overhead (0.23 ms a query on XLA:CPU, against 0.02 ms on the host:
   ``experiments/transposed_profile.py``); the usual case is one to a
   few candidate segments. A block where the recount would cost more than
   the device passes below (spread-out RAC ties) is handed to them.

   *Top-k* (host ranking only): the candidate segments are those whose
   maximum reaches the ``k``-th largest maximum less the same slack (``k``
   segments each hold a reference of at least that key, so the ``k``-th best
   does too); they are recounted and ranked exactly, and the blocks' lists
   merge in rank order.

   *Device ranking* (any backend): a second program takes the first 16
   candidate segments (ascending), recounts their 512 references each from
   the query's bit-rows and finds the exact winner, ties to the lowest
   index, by integer cross-multiplication (:func:`flash_jax.search._compare`).
   When more segments held candidates, a pass over the block marks the
   segments holding a candidate *strictly* better than that winner (a tie in
   a later segment has a higher index) and the ranking reruns on them, until
   no segment is left (the whole block's counts are computed for these
   passes only): exact either way, one or two extra passes where ties are
   spread out (e.g. a query denser than every reference, where RAC ranks by
   ``S`` alone). ``k_max = 0`` (no overlap anywhere) ties every reference:
   the block's first one wins.

   Block winners merge into the running best with the same exact comparison;
   ties go to the lowest reference index, also across blocks. Padding
   references have ``S = 0`` and a higher index than every real one, so they
   never win.

The returned score is ``S_w = |Q| * S / max(|R|, |Q|)`` as float32 (``S``
without RAC), bit for bit what :func:`flash_jax.flash_match` returns, and the
indices are identical. An empty query scores 0 everywhere and gets index 0.

Cost. A query reads ``k`` rows of ``N / 32`` words (O(k N / 32) words, ~12 ops
per word per row, 8 references per op) plus ~3 bytes per reference for the
filter (the nibble groups, written and read, and the fp16 inverse
popcounts); the dense kernel reads
700 bytes per 86x65 reference. The transposed index wins for sparse queries
(sub-ms windows: tens of active pixels); the dense kernel wins for dense
queries and large batches (its queries-in-lanes layout shares each database
load between queries); ``experiments/transposed_vs_dense.py`` measures the
crossover.

Memory: the rows take ``(n_pixels + 1) * N / 8`` bytes (the packed
database's size), plus 6 bytes per reference for the popcounts (int32) and
inverse popcounts (fp16) on the device and 4 on the host (the popcounts in
reference order, for the host ranking). Scratch per query and block: the
nibble groups, ``groups / 2`` bytes per reference (``groups = rows / 15``: 1
byte at 30 rows), the maxima (4 bytes per segment of 512), and only for the
device ranking's passes the byte counts (1 byte per reference, 4 above 240
rows). Queries run one per call by default (``query_batch``); with the host
ranking, the next queries' filters are dispatched while the host ranks the
current one.
"""

from __future__ import annotations

import collections
import functools
import itertools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ._chunks import check_chunk, check_positive, check_same_words, check_top_k, next_pow2
from ._compile import CPU_OPTIONS, on_cpu
from .search import _check_packed as _check_packed_dense
from .transposed_kernels import (
    _INV_SCALE,
    _INVALID_INDEX,
    _MIN_BLOCK,
    _SLACK,
    _better_kernel,
    _bucket,
    _count_kernel,
    _filter_kernel,
    _initial_best,
    _position_refs,
    _resolve_kernel,
)

__all__ = ["TransposedIndex", "build_transposed_index", "transposed_match"]

_SMALL_PRODUCTS = 46340  # n_pixels up to this: S1 * M2 fits int32
_BUILD_BLOCK = 65536  # references transposed per call while building


@dataclass(frozen=True)
class TransposedIndex:
    """A reference database as one bit-row per pixel, in blocks (device arrays).

    Attributes:
      blocks: per block, uint32 ``(n_pixels + 1, J, 16)``: word ``16 j + l`` of
        row ``p`` has bit ``i`` set when reference ``block_start + 32 (16 j +
        l) + i`` has pixel ``p``; the last row is all zero (bucket padding), so
        are the columns past ``n_refs``.
      block_popcounts: per block, int32 ``(32, J, 16)``, ``|R|`` per reference
        in position order (module docstring); 0 for padding.
      block_inverse: per block, float16 ``(32, J, 16)``, ``fl16(1024 / max(|R|,
        1))`` in position order (the RAC filter; exactness does not depend on
        it).
      n_refs: number of real references.
      frame_words: words per packed frame.
      n_pixels: pixels per frame (``W * H`` when built with ``frame_size``,
        else ``32 * frame_words``).
      chunk: references per block (a multiple of 512).
      ref_popcounts: int32 ``(n_blocks * chunk,)``, ``|R|`` in reference
        order on the host (0 for padding): the host ranking's copy.
    """

    blocks: tuple[jax.Array, ...]
    block_popcounts: tuple[jax.Array, ...]
    block_inverse: tuple[jax.Array, ...]
    n_refs: int
    frame_words: int
    n_pixels: int
    chunk: int
    ref_popcounts: np.ndarray

    @classmethod
    def build(cls, packed_refs, *, frame_size=None, ref_chunk: int = 1 << 21) -> TransposedIndex:
        """Same as :func:`build_transposed_index`."""
        return build_transposed_index(packed_refs, frame_size=frame_size, ref_chunk=ref_chunk)

    @property
    def n_words(self) -> int:
        return int(self.frame_words)

    @property
    def rows(self) -> np.ndarray:
        """uint32 ``(n_pixels + 1, n_blocks * chunk // 32)``: all bit-rows (a host copy)."""
        return np.concatenate([np.asarray(b).reshape(b.shape[0], -1) for b in self.blocks], 1)

    @property
    def popcounts(self) -> np.ndarray:
        """int32 ``(n_refs,)``: ``|R|`` per reference in reference order (a host copy)."""
        return self.ref_popcounts[: self.n_refs].copy()


def _check_packed(name: str, arr) -> np.ndarray:
    """The dense kernel's validation (dtype, shape, frame width), as a numpy array."""
    return np.asarray(_check_packed_dense(name, arr))


def _unpack(packed: np.ndarray) -> np.ndarray:
    """``uint32 (n, words)`` -> uint8 0/1 ``(n, 32 * words)``, bit order of bits.py."""
    little = np.ascontiguousarray(packed, dtype="<u4")
    return np.unpackbits(little.view(np.uint8), axis=1, bitorder="little")


@functools.partial(jax.jit, compiler_options=CPU_OPTIONS)
def _transpose_bits(refs):
    """uint32 ``(32 M, n_words)`` frames -> ``(32 n_words, M)`` bit-rows.

    Bit ``j`` of ``out[p, m]`` is pixel ``p`` of frame ``32 m + j`` (a 32-term
    OR chain per output word, vectorised along ``m``; ~6x the numpy
    unpack/transpose/pack it replaced).
    """
    n, n_words = refs.shape
    x = refs.reshape(n // 32, 32, n_words).transpose(2, 1, 0)  # (n_words, 32, M)
    bit = jnp.arange(32, dtype=jnp.uint32)[None, :, None]
    out = None
    for j in range(32):
        t = ((x[:, j, None, :] >> bit) & jnp.uint32(1)) << jnp.uint32(j)
        out = t if out is None else out | t
    return out.reshape(n_words * 32, n // 32)


def build_transposed_index(
    packed_refs, *, frame_size=None, ref_chunk: int = 1 << 21
) -> TransposedIndex:
    """Transpose a packed database into a :class:`TransposedIndex` (once; reuse it).

    Args:
      packed_refs: uint32 ``(n_ref, n_words)`` packed reference frames.
      frame_size: optional ``(width, height)``; then only the ``W * H`` real
        pixels get a row, and padding bits must be zero. Without it every bit
        of a frame gets a row (``32 * n_words``), which is also exact.
      ref_chunk: at most this many references per block, a power of two >=
        512 (default 2**21). The blocks are made equal (a multiple of 512
        references each, so the padding is below 512 per block); one block is
        searched per kernel call, scratch is ~1 byte per block reference and
        query.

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
    ref_chunk = check_chunk(ref_chunk, minimum=_MIN_BLOCK)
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
    n_blocks = -(-n_refs // ref_chunk)
    segments = -(-n_refs // (n_blocks * _MIN_BLOCK))  # equal blocks, each <= ref_chunk
    chunk = segments * _MIN_BLOCK
    spare = 32 * n_words - n_pixels  # padding bits of the last word must be zero
    if spare and np.any(refs[:, -1] >> np.uint32(32 - spare)):
        raise ValueError(
            f"packed_refs have padding bits set past pixel {n_pixels} "
            f"(frame_size={frame_size}; corrupt data?)"
        )
    pos = _position_refs(segments)
    step = min(_BUILD_BLOCK, next_pow2(chunk))  # references transposed per call
    blocks, pops_out, inv_out = [], [], []
    ref_pops = np.zeros(n_blocks * chunk, np.int32)
    for b0 in range(0, n_refs, chunk):
        rows = np.zeros((n_pixels + 1, chunk // 32), np.uint32)
        pops = np.zeros(chunk, np.int32)
        stop = min(b0 + chunk, n_refs)
        for start in range(b0, stop, step):
            part = refs[start : min(start + step, stop)]
            local = start - b0
            pops[local : local + len(part)] = np.bitwise_count(part).sum(axis=1, dtype=np.int32)
            if len(part) < step:
                part = np.concatenate([part, np.zeros((step - len(part), n_words), np.uint32)])
            planes = np.asarray(_transpose_bits(jnp.asarray(part)))  # (32 * n_words, step // 32)
            width = min(step, chunk - local) // 32
            rows[:n_pixels, local // 32 : local // 32 + width] = planes[:n_pixels, :width]
        ref_pops[b0 : b0 + chunk] = pops
        pops_pos = pops[pos]
        inverse = (np.float32(_INV_SCALE) / np.maximum(pops_pos, 1)).astype(np.float16)
        blocks.append(jnp.asarray(rows.reshape(n_pixels + 1, segments, 16)))
        pops_out.append(jnp.asarray(pops_pos))
        inv_out.append(jnp.asarray(inverse))
    return TransposedIndex(
        blocks=tuple(blocks),
        block_popcounts=tuple(pops_out),
        block_inverse=tuple(inv_out),
        n_refs=int(n_refs),
        frame_words=int(n_words),
        n_pixels=int(n_pixels),
        chunk=chunk,
        ref_popcounts=ref_pops,
    )


def _device_block(best, seg_max, block, ids, q_pop, start, *, rac, wide, cpu):
    """One block's exact winners merged into ``best``, ranked on the device (any backend).

    ``block``: the block's ``(rows, pops, inv)``; ``seg_max``: its filter
    maxima for the queries ``ids``. The whole block's counts are computed
    only when the candidates span more than the fast path's segments.
    Returns the merged best ``(s, m, idx)`` and its ``(idx, score)``.
    """
    rows, pops, inv = block
    data = (rows, ids, pops, inv, q_pop)
    cand, complete, thr, merged, result = _resolve_kernel(
        best, seg_max, None, None, *data, start, rac=rac, wide=wide, on_cpu=cpu
    )
    counts = None
    while not bool(complete):  # candidates in many segments: look for strictly better ones
        if counts is None:
            counts = _count_kernel(rows, ids, on_cpu=cpu)
        eligible = _better_kernel(
            counts, pops, inv, q_pop, thr, cand, rac=rac, wide=wide, on_cpu=cpu
        )
        cand, complete, _, merged, result = _resolve_kernel(
            best, seg_max, eligible, cand, *data, start, rac=rac, wide=wide, on_cpu=cpu
        )
    return merged, result


def _search_device(ids, q_pop, index: TransposedIndex, *, rac: bool):
    """``(idx, score)`` of a padded query block ``ids (n_q, bucket)``, ranked on the device."""
    cpu = on_cpu(index.blocks[0])
    wide = index.n_pixels > _SMALL_PRODUCTS
    best = _initial_best(ids.shape[0])
    blocks = zip(index.blocks, index.block_popcounts, index.block_inverse, strict=True)
    for b, (rows, pops, inv) in enumerate(blocks):
        seg_max = _filter_kernel(rows, ids, inv, q_pop, rac=rac, on_cpu=cpu)
        start = np.int32(b * index.chunk)
        best, result = _device_block(
            best, seg_max, (rows, pops, inv), ids, q_pop, start, rac=rac, wide=wide, cpu=cpu
        )
    return result


def _host_affordable(k: int, n_cand: int, rows: int, n_segments: int) -> bool:
    """Whether ranking ``n_cand`` candidate segments on the host beats the device passes.

    On the 2-core CPU the host recount costs ~0.1 us per active pixel and
    segment (``k * n_cand``), the device passes about the counting program
    again (~0.005 us per bucket row and segment of the block; both measured
    by ``experiments/transposed_profile.py``) plus their ranking programs
    (~0.5 ms, a development estimate).
    """
    return 0.1 * k * n_cand <= 0.005 * rows * n_segments + 500.0


def _recount(rows, pixels: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """``S`` of every reference of the segments ``segs``: ``(len(segs), 512)``, reference order.

    Recounted from the bit-rows of the query's active ``pixels`` (a host view
    of the block, ``(n_pixels + 1, J, 16)``): bit ``i`` of word ``16 j + l``
    is reference ``512 j + 32 l + i``. Summed in the narrowest type that
    holds ``len(pixels)`` (casting to int32 while summing was 4x slower).
    """
    words = rows[pixels[:, None], segs]  # (k, n, 16) uint32
    bits = np.unpackbits(words.view(np.uint8), axis=-1, bitorder="little")  # (k, n, 512)
    return bits.sum(axis=0, dtype=np.uint8 if len(pixels) < 256 else np.int32)


def _denominators(pops: np.ndarray, segs: np.ndarray, q_pop: int) -> np.ndarray:
    """RAC's ``M = max(|R|, |Q|, 1)`` for the references of ``segs``: ``(len(segs), 512)``."""
    return np.maximum(pops.reshape(-1, _MIN_BLOCK)[segs], max(q_pop, 1))


def _scores(s, m, q_pop, *, rac: bool) -> np.ndarray:
    """float32 ``S_w = |Q| * S / M`` (``S`` without RAC), the operations of ``_finish``.

    ``s``, ``m``: ``(n_q,)`` or ``(n_q, k)``; ``q_pop``: ``(n_q,)``.
    """
    score = np.asarray(s, np.float32)
    if not rac:
        return score
    q = np.asarray(q_pop, np.float32).reshape((-1,) + (1,) * (score.ndim - 1))
    return q * score / np.asarray(m, np.float32)


def _host_best(rows, pixels: np.ndarray, segs: np.ndarray, pops: np.ndarray, q_pop: int, *, rac):
    """Exact best ``(s, m, local index)`` over every reference of the segments ``segs``.

    :func:`_recount` gives ``S`` in reference order, so with ``segs``
    ascending the first maximum is the lowest index. ``S / M`` in float64
    ranks exactly: two different fractions with denominators below 2**26
    differ by more than float64's resolution, and equal fractions round to
    the same double. ``pops`` is the block's ``|R|`` in reference order. Few
    numpy calls: their overhead, not the work, is the cost.
    """
    s = _recount(rows, pixels, segs)  # (n, 512)
    if rac:
        m = _denominators(pops, segs, q_pop)
        i = int(np.argmax(s / m))
        m_i = int(m.flat[i])
    else:
        i = int(np.argmax(s))
        m_i = 1
    return int(s.flat[i]), m_i, int(_MIN_BLOCK * segs[i // _MIN_BLOCK] + i % _MIN_BLOCK)


def _launch_host(ids, q_pop, index: TransposedIndex, *, rac: bool):
    """Dispatch every block's filter program for a query block (asynchronous)."""
    return [
        _filter_kernel(rows, ids, inv, q_pop, rac=rac, on_cpu=True)
        for rows, inv in zip(index.blocks, index.block_inverse, strict=True)
    ]


def _rank_host(launched, ids, q_pop, index: TransposedIndex, *, rac: bool):
    """The exact winners of a query block ranked on the host (numpy; CPU indexes only).

    ``launched``: the filter maxima of every block (:func:`_launch_host`).
    The device program counts and folds the filter's segment maxima only
    (no counts are written); the host picks each query's candidate segments
    (the filter threshold of :func:`_resolve_one`), recounts their
    references from the bit-rows (a zero-copy view) and ranks them exactly.
    This skips the ranking program and its per-op overhead (0.23 ms a query
    on XLA:CPU, ``experiments/transposed_profile.py``). Without RAC the
    filter is exact (``S``), so only the first candidate segment is ranked.
    A block where some query has so many candidate segments that recounting
    them costs more than the device passes (:func:`_host_affordable`:
    spread-out RAC ties) is ranked by those passes instead.

    Returns numpy ``(idx int32, score float32)``, each ``(n_q,)``.
    """
    wide = index.n_pixels > _SMALL_PRODUCTS
    n_q = ids.shape[0]
    slack = np.float32(_SLACK if rac else 0.0)
    best = [[-1, 1, _INVALID_INDEX] for _ in range(n_q)]
    blocks = zip(launched, index.blocks, index.block_popcounts, index.block_inverse, strict=True)
    for b, (seg_max, rows, pops, inv) in enumerate(blocks):
        start = b * index.chunk
        seg = np.asarray(seg_max)  # (n_q, J) float32; waits for the block
        k_max = seg.max(axis=1)
        thr = k_max - k_max * slack
        cand = [np.flatnonzero(seg[q] >= thr[q]) for q in range(n_q)]
        if not rac:  # the filter is S itself: the first candidate segment holds the lowest
            cand = [c[:1] for c in cand]  # index of the maximum
        n_seg, rows_q = seg.shape[1], ids.shape[1]
        if any(
            k_max[q] > 0 and not _host_affordable(int(q_pop[q]), len(c), rows_q, n_seg)
            for q, c in enumerate(cand)
        ):
            dev = tuple(jnp.asarray(np.array(col, np.int32)) for col in zip(*best, strict=True))
            block = (rows, pops, inv)
            merged, _ = _device_block(
                dev, seg_max, block, ids, q_pop, np.int32(start), rac=rac, wide=wide, cpu=True
            )
            best = [list(v) for v in zip(*(np.asarray(x).tolist() for x in merged), strict=True)]
            continue
        rows_h = np.asarray(rows)
        pops_h = index.ref_popcounts[start : start + index.chunk]
        for q in range(n_q):
            if k_max[q] <= 0:  # no overlap anywhere: every reference ties, the first one wins
                s, m, r = 0, 1, 0
            else:
                pixels = ids[q, : q_pop[q]]  # the active pixels (the rest pads the bucket)
                s, m, r = _host_best(rows_h, pixels, cand[q], pops_h, int(q_pop[q]), rac=rac)
            bs, bm, br = best[q]
            if s * bm > bs * m or (s * bm == bs * m and start + r < br):
                best[q] = [s, m, start + r]
    s, m, idx = (np.array(col) for col in zip(*best, strict=True))
    return idx.astype(np.int32), _scores(s, m, q_pop, rac=rac)


def _host_top_k(rows, pixels, segs, pops, q_pop: int, n_valid: int, k: int, *, rac: bool):
    """Exact ``k`` best ``(s, m, local index)`` arrays over the references of ``segs``.

    As :func:`_host_best` (same recount, same float64 ranking), in rank order:
    higher ``S / M`` first, ties -> lower index; references at or past
    ``n_valid`` (the padding of the last block) are left out.
    """
    s = _recount(rows, pixels, segs).reshape(-1).astype(np.int64)
    local = (_MIN_BLOCK * segs[:, None].astype(np.int64) + np.arange(_MIN_BLOCK)).reshape(-1)
    m = _denominators(pops, segs, q_pop).reshape(-1) if rac else np.ones_like(s)
    keep = local < n_valid
    s, m, local = s[keep], m[keep].astype(np.int64), local[keep]
    order = np.lexsort((local, -(s / m)))[:k]
    return s[order], m[order], local[order]


def _rank_host_top_k(launched, ids, q_pop, index: TransposedIndex, k: int, *, rac: bool):
    """The exact ``k`` best of a query block, ranked on the host (CPU indexes).

    Per block and query the candidate segments are those whose filter maximum
    reaches the ``k``-th largest maximum less the filter's slack: ``k``
    segments each hold a reference of at least that key, so the ``k``-th
    best reference does too, and every one of the ``k`` best lies in such a
    segment (the argument of :func:`_resolve_one`, with the ``k``-th maximum
    for the first). They are recounted and ranked exactly; the block lists
    merge in rank order. Returns numpy ``(idx int32, score float32)``, each
    ``(n_q, k)``.
    """
    n_q = ids.shape[0]
    slack = np.float32(_SLACK if rac else 0.0)
    lists = [[np.zeros(0, np.int64)] * 3 for _ in range(n_q)]  # s, m, global index
    for b, (seg_max, rows) in enumerate(zip(launched, index.blocks, strict=True)):
        start = b * index.chunk
        n_valid = min(index.chunk, index.n_refs - start)
        seg = np.asarray(seg_max)  # (n_q, J) float32; waits for the block
        rows_h = np.asarray(rows)
        pops_h = index.ref_popcounts[start : start + index.chunk]
        kk = min(k, seg.shape[1])
        for q in range(n_q):
            v = np.partition(seg[q], seg.shape[1] - kk)[seg.shape[1] - kk]  # kk-th largest
            if v <= 0:  # every reference at key 0 is a candidate: the first ones win
                local = np.arange(min(k, n_valid), dtype=np.int64)
                s, m = np.zeros_like(local), np.ones_like(local)
            else:
                segs = np.flatnonzero(seg[q] >= v - v * slack)
                pixels = ids[q, : q_pop[q]]
                s, m, local = _host_top_k(
                    rows_h, pixels, segs, pops_h, int(q_pop[q]), n_valid, k, rac=rac
                )
            new = (s, m, start + local)
            merged = [np.concatenate([a, x]) for a, x in zip(lists[q], new, strict=True)]
            order = np.lexsort((merged[2], -(merged[0] / merged[1])))[:k]
            lists[q] = [x[order] for x in merged]
    s, m, idx = (np.stack(col) for col in zip(*lists, strict=True))
    return idx.astype(np.int32), _scores(s, m, q_pop, rac=rac)


_IN_FLIGHT = 8  # query blocks whose filters are dispatched ahead of the host ranking
_to_device = jax.jit(lambda idx, score: (idx, score))  # both results in one dispatch


def _match_host(jobs, index: TransposedIndex, *, rac: bool, n_query: int, top_k=None):
    """Host-ranked results of ``jobs`` (``(members, ids, q_pop)`` query blocks), pipelined.

    The filters of up to ``_IN_FLIGHT`` blocks are dispatched ahead, so the
    device counts the next queries while the host ranks the current ones.
    Returns jax ``(idx, score)``, each ``(n_query,)``, or ``(n_query, top_k)``.
    """
    shape = (n_query,) if top_k is None else (n_query, top_k)
    out_idx = np.zeros(shape, np.int32)
    out_score = np.zeros(shape, np.float32)
    queue = collections.deque()
    for job in itertools.chain(jobs, [None] * _IN_FLIGHT):
        if job is not None:
            members, ids, q_pop = job
            queue.append((members, ids, q_pop, _launch_host(ids, q_pop, index, rac=rac)))
        if queue and (job is None or len(queue) > _IN_FLIGHT):
            members, ids, q_pop, launched = queue.popleft()
            if top_k is None:
                idx, score = _rank_host(launched, ids, q_pop, index, rac=rac)
            else:
                idx, score = _rank_host_top_k(launched, ids, q_pop, index, top_k, rac=rac)
            out_idx[members] = idx[: len(members)]
            out_score[members] = score[: len(members)]
    if n_query == 1 and top_k is None:  # one dispatch for both (jnp.asarray: ~26 us each)
        return _to_device(out_idx, out_score)
    return jnp.asarray(out_idx), jnp.asarray(out_score)  # no compilation per query count


# --------------------------------------------------------------------------- public entry


def transposed_match(
    queries_packed,
    index: TransposedIndex,
    *,
    rac: bool = True,
    top_k: int | None = None,
    query_batch: int = 1,
    host_ranking: bool | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Best reference for every query, via the transposed index (exact).

    Same semantics as :func:`flash_jax.flash_match`: identical indices and
    float32 scores (``S_w``, or ``S`` without RAC), ties -> lowest reference
    index, an empty query gets index 0 and score 0.

    Args:
      queries_packed: uint32 ``(n_query, n_words)`` packed query frames.
      index: a :class:`TransposedIndex` from :func:`build_transposed_index`.
      rac: apply Reference Activity Compensation (default True).
      top_k: None for the single best match; an int for the ``top_k`` best
        in rank order, as :func:`flash_jax.flash_match` returns them (host
        ranking only, i.e. an index on CPU).
      query_batch: at most this many queries per compiled call (default 1:
        at N = 1.3x10^6, 16 queries took 1.5x (27 pixels) and 3.8x (170
        pixels) longer in calls of 4, 64 queries of 27 pixels 103 ms in
        calls of 64 against 33 ms one by one:
        ``experiments/results/transposed/`` and its ``query_batch_{4,64}/``). Queries are
        grouped by bucket (padded active-pixel count); a group's last block
        is padded to a power of two, so calls compile once per (bucket,
        block size).
      host_ranking: where the exact ranking of the filtered candidates runs
        (the counting and the filter always run on the index's device).
        None (default): on the host when the index lives on CPU, else on
        the device; False forces the device ranking (any backend); True
        forces the host ranking (CPU indexes only: it reads the bit-rows
        through a zero-copy view). Both are exact and return identical
        results; the host ranking skips the device ranking program and its
        per-op overhead (0.23 ms a query on XLA:CPU, against 0.02 ms on the
        host: ``experiments/transposed_profile.py``).

    Returns:
      ``(indices, scores)``: int32 and float32 ``(n_query,)`` (``(n_query,
      top_k)`` with ``top_k``), ``indices[query]`` into the references.

    Raises:
      TypeError: non-uint32 queries, ``index`` not a TransposedIndex, or
        ``host_ranking`` not None or a bool.
      NotImplementedError: ``top_k`` with the device ranking.
      ValueError: wrong shape, word count different from the index's, padding
        bits set past ``index.n_pixels``, invalid ``query_batch``, ``top_k``
        not in ``1 .. n_refs``, ``host_ranking=True`` with an index off the
        CPU.
    """
    if not isinstance(index, TransposedIndex):
        raise TypeError(
            f"index must be a TransposedIndex (see build_transposed_index), got {type(index)}"
        )
    queries = _check_packed("queries_packed", queries_packed)
    check_same_words(queries.shape[1], index.frame_words, "the index has")
    k = None if top_k is None else check_top_k(top_k, index.n_refs)
    query_batch = check_positive("query_batch", query_batch)
    cpu = on_cpu(index.blocks[0])
    if host_ranking is None:
        host = cpu
    elif isinstance(host_ranking, (bool, np.bool_)):
        host = bool(host_ranking)
        if host and not cpu:
            raise ValueError("host_ranking=True needs an index on CPU (it reads the bit-rows)")
    else:
        raise TypeError(f"host_ranking must be None, True or False, got {host_ranking!r}")
    if k is not None and not host:
        raise NotImplementedError(
            "top_k on the transposed index needs the host ranking (an index on CPU); "
            "use flash_jax.flash_match for top-k on other devices"
        )
    n_query = queries.shape[0]
    if n_query == 0:
        shape = (0,) if k is None else (0, k)
        return jnp.zeros(shape, jnp.int32), jnp.zeros(shape, jnp.float32)
    spare = 32 * index.frame_words - index.n_pixels  # padding bits of the last word
    if spare and np.any(queries[:, -1] >> np.uint32(32 - spare)):
        raise ValueError(
            f"queries have bits set past pixel {index.n_pixels} (the index's frame size)"
        )
    q_pop = np.bitwise_count(queries).sum(axis=1, dtype=np.int32)
    q_rows, pixels = np.nonzero(_unpack(queries))
    if n_query == 1:  # the latency path: no grouping
        ids = np.full((1, _bucket(int(q_pop[0]))), index.n_pixels, np.int32)
        ids[0, : len(pixels)] = pixels
        jobs = [(np.zeros(1, np.int64), ids, q_pop)]
    else:
        jobs = _query_blocks(q_pop, q_rows, pixels, index.n_pixels, query_batch)
    if host:
        return _match_host(jobs, index, rac=bool(rac), n_query=n_query, top_k=k)
    out_idx = np.zeros(n_query, np.int32)
    out_score = np.zeros(n_query, np.float32)
    for members, ids, blk_pop in jobs:
        i, s = _search_device(ids, blk_pop, index, rac=bool(rac))
        if len(jobs) == 1 and len(members) == n_query:  # one block, queries in order
            return (i, s) if i.shape[0] == n_query else (i[:n_query], s[:n_query])
        out_idx[members] = np.asarray(i)[: len(members)]
        out_score[members] = np.asarray(s)[: len(members)]
    return jnp.asarray(out_idx), jnp.asarray(out_score)


def _query_blocks(q_pop, q_rows, pixels, n_pixels: int, query_batch: int):
    """Queries grouped by bucket into blocks of at most ``query_batch``: ``(members, ids,
    q_pop)`` each, ``ids`` int32 ``(size, bucket)`` padded with the zero row ``n_pixels``
    and ``size`` a power of two (padding queries have no active pixel)."""
    n_query = len(q_pop)
    buckets = np.array([_bucket(int(k)) for k in q_pop])
    # position of each active pixel within its query's list
    rank = np.arange(len(q_rows)) - np.searchsorted(q_rows, np.arange(n_query))[q_rows]
    jobs = []
    for bucket in np.unique(buckets):
        members = np.flatnonzero(buckets == bucket)
        ids = np.full((n_query, int(bucket)), n_pixels, np.int32)
        mine = buckets[q_rows] == bucket
        ids[q_rows[mine], rank[mine]] = pixels[mine]
        ids = ids[members]
        for start in range(0, len(members), query_batch):
            block = members[start : start + query_batch]
            size = min(query_batch, next_pow2(len(block)))
            blk_ids, blk_pop = ids[start : start + query_batch], q_pop[block]
            if len(block) < size:
                fill = size - len(block)
                blk_ids = np.concatenate([blk_ids, np.full((fill, bucket), n_pixels)])
                blk_pop = np.concatenate([blk_pop, np.zeros(fill, np.int32)])
            jobs.append((block, blk_ids.astype(np.int32), blk_pop))
    return jobs
