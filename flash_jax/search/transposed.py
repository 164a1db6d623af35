"""An exact transposed (bit-sliced) index for sparse, sub-millisecond queries.

Layout: one **bit-row per pixel**. Bit ``j`` of word ``w`` of row ``p`` is
set when reference ``32 * w + j`` has pixel ``p`` active (pixels numbered as
in :mod:`flash_jax.bits`: pixel ``(y, x)`` is ``p = y * W + x``). One extra
all-zero row (row ``n_pixels``) pads queries to a bucket size. The references
are cut into equal *blocks* (a multiple of 512 references, at most 2**21 by
default); each block is one device array ``(n_pixels + 1, J, 16)`` uint32
(``J = block / 512``), zero-padded past the last reference.

Algorithm, per query and block (XLA programs in
:mod:`flash_jax.search.transposed_programs`):

1. the query's ``k`` active pixels, padded with the zero row to a bucket
   (15, 30, 45, 60, 90, 120, 180, 240 rows, then 480, 960, ...), so that a
   new ``k`` in the same bucket never recompiles;
2. *counting*: the ``k`` bit-rows are summed vertically with SWAR counters
   (4-bit counters per group of 15 rows, then 8-bit counters up to 240 rows,
   int32 above), giving ``S = |Q AND R|`` for every reference;
3. *filter*: per segment of 512 references the maximum of a float key, ``S``
   without RAC (exact) or ``S * min(fl16(1024 / max(|R|, 1)), 1024 / max(|Q|,
   1))`` with RAC (relative error below ``2**-10``, so every exact maximiser
   of ``S / max(|R|, |Q|, 1)`` has ``key >= k_max (1 - 2**-8)``): the
   segments reaching that threshold hold every candidate;
4. *exact ranking* of the candidate segments, on the host (CPU indexes, the
   default there: the references of the candidate segments are recounted
   from a zero-copy view of the bit-rows and ranked in float64, exact) or on
   the device (any backend, ``host_ranking=False``: the first 16 candidate
   segments are recounted and ranked by integer cross-multiplication, then
   passes over the block look for strictly better candidates until none is
   left). Top-k (host ranking): the segments reaching the ``k``-th largest
   maximum less the same slack hold the ``k`` best.

Block winners merge with the one rule of :mod:`flash_jax.search.ranking`;
ties go to the lowest reference index, also across blocks. Results (indices
and float32 scores ``S_w``, ``S`` without RAC) are bit-identical to
:func:`flash_jax.flash_match`. An empty query gets index 0 and score 0.

Cost: a query reads ``k`` rows of ``N / 32`` words (``k N / 8`` bytes) plus
~3 bytes per reference for the filter; the dense kernel reads ``4 n_words``
bytes per reference. :mod:`flash_jax.search.choice` picks the faster layout.

Memory, for ``N`` references of ``n_words`` words (``n_pixels <= 32 n_words``
rows; ``N'``: ``N`` rounded up to the blocks, less than 512 more per block):

* on the device: the rows, ``(n_pixels + 1) N' / 8`` bytes (about the packed
  database's ``4 n_words N``), plus 6 bytes per reference (int32 popcounts,
  fp16 inverse popcounts);
* on the host: 4 bytes per reference (the popcounts in reference order, for
  the host ranking), nothing else: on CPU the host ranking reads the device
  rows through a zero-copy view;
* building: each block is allocated once on the device and filled in place
  (its buffer donated to the program that transposes the next 65,536
  references), so no host copy of the rows exists; the transient is one part
  in flight (65,536 frames, their bit-rows and the program's scratch),
  independent of ``N``;
* a search: ~1 byte per block reference and query of scratch.

Design notes and measurements: ``experiments/results/search_notes.md``.
"""

from __future__ import annotations

import collections
import itertools
from dataclasses import dataclass, field, replace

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
from .choice import CostModel, measured_model
from .compiled import Compiled, default_on_cpu, on_cpu
from .transposed_programs import (
    FILTER_SLACK,
    INV_SCALE,
    SEGMENT,
    better_kernel,
    bucket,
    count_kernel,
    filter_kernel,
    initial_best,
    position_refs,
    recount,
    resolve_kernel,
)

__all__ = ["TransposedIndex", "build_transposed_index", "transposed_match"]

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
        order on the host (0 for padding): the host ranking's copy (4 bytes
        per reference; the only host data).
      frame_size: ``(width, height)`` when built with one, else None.
    """

    blocks: tuple[jax.Array, ...]
    block_popcounts: tuple[jax.Array, ...]
    block_inverse: tuple[jax.Array, ...]
    n_refs: int
    frame_words: int
    n_pixels: int
    chunk: int
    ref_popcounts: np.ndarray
    frame_size: tuple[int, int] | None = None
    query_batch: int | None = None
    host_ranking: bool | None = None
    cost_model: CostModel | None = field(default=None, compare=False)

    def __post_init__(self):
        if self.query_batch is not None:
            object.__setattr__(self, "query_batch", check_positive("query_batch", self.query_batch))
        if self.host_ranking is not None and not isinstance(self.host_ranking, bool | np.bool_):
            raise TypeError(f"host_ranking must be None, True or False, got {self.host_ranking!r}")
        if self.cost_model is not None and not isinstance(self.cost_model, CostModel):
            raise TypeError(
                f"cost_model must be a CostModel or None, got {type(self.cost_model).__name__}"
            )

    @classmethod
    def build(
        cls,
        packed_refs,
        *,
        frame_size=None,
        ref_chunk: int = 1 << 21,
        query_batch: int | None = None,
        host_ranking: bool | None = None,
        cost_model: CostModel | None = None,
    ) -> TransposedIndex:
        """:func:`build_transposed_index`, with the search options fixed as attributes.

        ``query_batch``, ``host_ranking`` and ``cost_model`` are those of
        :func:`transposed_match`; :meth:`search` and :meth:`ranked` use them.
        """
        if query_batch is not None:  # checked before the (long) build
            query_batch = check_positive("query_batch", query_batch)
        index = build_transposed_index(packed_refs, frame_size=frame_size, ref_chunk=ref_chunk)
        return replace(
            index, query_batch=query_batch, host_ranking=host_ranking, cost_model=cost_model
        )

    def search(
        self, queries, *, k: int | None = None, rac: bool = True
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference(s) of every query (the index contract): :func:`transposed_match`.

        Identical results to :meth:`flash_jax.search.DenseIndex.search`; the
        attributes ``query_batch``, ``host_ranking`` and ``cost_model`` as for
        :func:`transposed_match`.
        """
        return transposed_match(
            queries,
            self,
            rac=rac,
            k=k,
            query_batch=self.query_batch,
            host_ranking=self.host_ranking,
            cost_model=self.cost_model,
        )

    def ranked(self, queries, *, k: int, rac: bool):
        """Exact winners ``(s, m, idx)``, int64 numpy ``(n_query, k)`` each (the index contract).

        Checks as :func:`transposed_match`.
        """
        k = check_top_k(k, self.n_refs)
        top = None if k == 1 else k  # the top-1 ranking is the faster path
        prepared = _prepare_queries(
            queries, self, k=top, query_batch=self.query_batch,
            host_ranking=self.host_ranking, frame_size=None, rac=rac,
        )  # fmt: skip
        if isinstance(prepared[0], jax.Array):
            return tuple(np.zeros((0, k), np.int64) for _ in range(3))
        rac, _, host, jobs, q_pop = prepared
        n_query = len(q_pop)
        if host:
            best = _match_host(jobs, self, rac=rac, n_query=n_query, k=top, model=self.cost_model)
            return tuple(b.reshape(n_query, k) for b in best)
        out = tuple(np.zeros((n_query, 1), np.int64) for _ in range(3))
        for members, ids, blk_pop in jobs:
            best, _ = _search_device(ids, blk_pop, self, rac=rac)
            for o, b in zip(out, best, strict=True):
                o[members, 0] = np.asarray(b)[: len(members)]
        return out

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


def active_pixels(queries: np.ndarray):
    """``(q_pop, q_rows, pixels)`` of checked uint32 ``(n, n_words)`` frames.

    ``q_pop`` int32 ``(n,)`` active pixels per frame; ``q_rows, pixels``
    (int64) every active pixel, by frame then pixel (``np.nonzero`` order).
    """
    q_pop = np.bitwise_count(queries).sum(axis=1, dtype=np.int32)
    q_rows, pixels = np.nonzero(_unpack(queries))
    return q_pop, q_rows, pixels


def _unpack(packed: np.ndarray) -> np.ndarray:
    """``uint32 (n, words)`` -> uint8 0/1 ``(n, 32 * words)``, bit order of bits.py."""
    little = np.ascontiguousarray(packed, dtype="<u4")
    return np.unpackbits(little.view(np.uint8), axis=1, bitorder="little")


def _transpose_bits_impl(refs):
    """uint32 ``(32 M, n_words)`` frames -> ``(32 n_words, M)`` bit-rows.

    Bit ``j`` of ``out[p, m]`` is pixel ``p`` of frame ``32 m + j`` (a 32-term
    OR chain per output word, vectorised along ``m``).
    """
    n, n_words = refs.shape
    x = refs.reshape(n // 32, 32, n_words).transpose(2, 1, 0)  # (n_words, 32, M)
    bit = jnp.arange(32, dtype=jnp.uint32)[None, :, None]
    out = None
    for j in range(32):
        t = ((x[:, j, None, :] >> bit) & jnp.uint32(1)) << jnp.uint32(j)
        out = t if out is None else out | t
    return out.reshape(n_words * 32, n // 32)


def _fill_impl(rows, part, segment, *, n_pixels: int, n_segments: int):
    """``rows`` with the bit-rows of ``part`` written from segment ``segment`` on.

    ``rows``: the block, uint32 ``(n_pixels + 1, J, 16)``, donated (updated in
    place, no second copy of the block); ``part``: ``32 M`` packed frames
    (:func:`_transpose_bits_impl`), of which the first ``512 n_segments``
    references are written.
    """
    planes = _transpose_bits_impl(part)[:n_pixels, : 16 * n_segments]
    planes = planes.reshape(n_pixels, n_segments, 16)
    return lax.dynamic_update_slice(rows, planes, (jnp.int32(0), segment, jnp.int32(0)))


_fill = Compiled(_fill_impl, ("n_pixels", "n_segments"), donate=("rows",))  # CPU options on CPU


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
    refs = np.asarray(check_database("packed_refs", packed_refs))
    n_refs, n_words = refs.shape
    ref_chunk = check_chunk(ref_chunk, minimum=SEGMENT)
    n_pixels = frame_pixels(frame_size, n_words)
    if frame_size is not None:
        frame_size = (int(frame_size[0]), int(frame_size[1]))
    n_blocks = -(-n_refs // ref_chunk)
    segments = -(-n_refs // (n_blocks * SEGMENT))  # equal blocks, each <= ref_chunk
    chunk = segments * SEGMENT
    check_padding("packed_refs", refs, n_pixels, frame_size)
    cpu = default_on_cpu()
    pos = position_refs(segments)
    step = min(_BUILD_BLOCK, next_pow2(chunk))  # references transposed per call
    blocks, pops_out, inv_out = [], [], []
    ref_pops = np.zeros(n_blocks * chunk, np.int32)
    for b0 in range(0, n_refs, chunk):
        # the block is allocated once on the device and filled in place (donated), so
        # no host copy of it exists: on CPU a host block + its device copy were 2x
        rows = jnp.zeros((n_pixels + 1, segments, 16), jnp.uint32)
        pops = ref_pops[b0 : b0 + chunk]
        stop = min(b0 + chunk, n_refs)
        for start in range(b0, stop, step):
            part = refs[start : min(start + step, stop)]
            local = start - b0
            pops[local : local + len(part)] = np.bitwise_count(part).sum(axis=1, dtype=np.int32)
            if len(part) < step:
                part = np.concatenate([part, np.zeros((step - len(part), n_words), np.uint32)])
            width = min(step, chunk - local) // SEGMENT  # segments written by this part
            rows = _fill(
                rows, part, np.int32(local // SEGMENT), n_pixels=n_pixels, n_segments=width,
                on_cpu=cpu,
            )  # fmt: skip
            rows.block_until_ready()  # one part in flight: queued parts held their scratch
        pops_pos = pops[pos]
        inverse = (np.float32(INV_SCALE) / np.maximum(pops_pos, 1)).astype(np.float16)
        blocks.append(rows)
        pops_out.append(jax.device_put(pops_pos))
        inv_out.append(jax.device_put(inverse))
    return TransposedIndex(
        blocks=tuple(blocks),
        block_popcounts=tuple(pops_out),
        block_inverse=tuple(inv_out),
        n_refs=int(n_refs),
        frame_words=int(n_words),
        n_pixels=int(n_pixels),
        chunk=chunk,
        ref_popcounts=ref_pops,
        frame_size=frame_size,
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
    cand, complete, thr, merged, result = resolve_kernel(
        best, seg_max, None, None, *data, start, rac=rac, wide=wide, on_cpu=cpu
    )
    counts = None
    while not bool(complete):  # candidates in many segments: look for strictly better ones
        if counts is None:
            counts = count_kernel(rows, ids, on_cpu=cpu)
        eligible = better_kernel(
            counts, pops, inv, q_pop, thr, cand, rac=rac, wide=wide, on_cpu=cpu
        )
        cand, complete, _, merged, result = resolve_kernel(
            best, seg_max, eligible, cand, *data, start, rac=rac, wide=wide, on_cpu=cpu
        )
    return merged, result


def _search_device(ids, q_pop, index: TransposedIndex, *, rac: bool):
    """Exact best ``(s, m, idx)`` and ``(idx, score)`` of a padded query block ``ids (n_q,
    bucket)``, ranked on the device."""
    cpu = on_cpu(index.blocks[0])
    wide = ranking.needs_wide(index.n_pixels)
    best = initial_best(ids.shape[0])
    blocks = zip(index.blocks, index.block_popcounts, index.block_inverse, strict=True)
    for b, (rows, pops, inv) in enumerate(blocks):
        seg_max = filter_kernel(rows, ids, inv, q_pop, rac=rac, on_cpu=cpu)
        start = np.int32(b * index.chunk)
        best, result = _device_block(
            best, seg_max, (rows, pops, inv), ids, q_pop, start, rac=rac, wide=wide, cpu=cpu
        )
    return best, result


def _host_affordable(k: int, n_cand: int, rows: int, n_segments: int, model, n_words: int) -> bool:
    """Whether ranking ``n_cand`` candidate segments on the host beats the device passes.

    Recounting one segment on the host is never dearer than the device's own
    count of the whole block; beyond that the cost model decides
    (:meth:`flash_jax.search.CostModel.host_affordable`, measured on this
    machine): ``model``, else the one of
    :func:`flash_jax.search.measured_model`, calibrated on first need.
    """
    if n_cand <= 1:
        return True
    if model is None:
        model = measured_model(n_words=n_words)
    return model.host_affordable(k, n_cand, rows, n_segments)


def _denominators(pops: np.ndarray, segs: np.ndarray, q_pop: int) -> np.ndarray:
    """RAC's ``M = max(|R|, |Q|, 1)`` for the references of ``segs``: ``(len(segs), 512)``."""
    return np.maximum(pops.reshape(-1, SEGMENT)[segs], max(q_pop, 1))


def _launch_host(ids, q_pop, index: TransposedIndex, *, rac: bool):
    """Dispatch every block's filter program for a query block (asynchronous)."""
    return [
        filter_kernel(rows, ids, inv, q_pop, rac=rac, on_cpu=True)
        for rows, inv in zip(index.blocks, index.block_inverse, strict=True)
    ]


def _rank_host(launched, ids, q_pop, index: TransposedIndex, *, rac: bool, model=None):
    """The exact winners of a query block ranked on the host (numpy; CPU indexes only).

    ``launched``: the filter maxima of every block (:func:`_launch_host`).
    The device program counts and folds the filter's segment maxima only
    (no counts are written); the host picks each query's candidate segments
    (the filter threshold of :func:`_resolve_one`), recounts their
    references from the bit-rows (a zero-copy view) and ranks them exactly,
    all queries of the block together (:func:`batch_best`). This skips the
    ranking program and its per-op overhead. Without RAC the
    filter is exact (``S``), so only the first candidate segment is ranked.
    A block where some query has so many candidate segments that recounting
    them costs more than the device passes (:func:`_host_affordable`:
    spread-out RAC ties) is ranked by those passes instead.

    Returns the exact winners ``(s, m, idx)``, int64 numpy ``(n_q,)`` each.
    """
    wide = ranking.needs_wide(index.n_pixels)
    n_q = ids.shape[0]
    slack = np.float32(FILTER_SLACK if rac else 0.0)
    best = None  # (s, m, idx) int64 (n_q,) once the first block is ranked
    blocks = zip(launched, index.blocks, index.block_popcounts, index.block_inverse, strict=True)
    for b, (seg_max, rows, pops, inv) in enumerate(blocks):
        start = b * index.chunk
        seg = np.asarray(seg_max)  # (n_q, J) float32; waits for the block
        k_max = seg.max(axis=1)
        mask = (seg >= (k_max - k_max * slack)[:, None]) & (k_max > 0)[:, None]
        if not rac:  # the filter is S itself: the first candidate segment holds the lowest
            first = np.argmax(mask, axis=1)  # index of the maximum
            mask = np.zeros_like(mask)
            mask[np.arange(n_q), first] = k_max > 0
        n_cand = mask.sum(axis=1)
        n_seg, rows_q = seg.shape[1], ids.shape[1]
        if any(
            not _host_affordable(int(q_pop[q]), int(n_cand[q]), rows_q, n_seg, model, index.n_words)
            for q in np.flatnonzero(n_cand > 1)
        ):
            if best is None:
                dev = initial_best(n_q)
            else:
                dev = tuple(jnp.asarray(col.astype(np.int32)) for col in best)
            merged, _ = _device_block(
                dev, seg_max, (rows, pops, inv), ids, q_pop, np.int32(start), rac=rac,
                wide=wide, cpu=True,
            )  # fmt: skip
            best = tuple(np.asarray(x).astype(np.int64) for x in merged)
            continue
        qi, si = np.nonzero(mask)  # by query, then ascending segment
        pops_h = index.ref_popcounts[start : start + index.chunk]
        s, m, local = batch_best(np.asarray(rows), ids, q_pop, qi, si, pops_h, rac=rac)
        best = ranking.host_merge_best(best, (s, m, local + start))
    return best


_RECOUNT_PIECES = 1 << 16  # (row, segment) pieces unpacked at a time: 32 MiB of bits


def batch_best(rows, ids, q_pop, qi, si, pops, *, rac: bool, piece: int = 16):
    """Exact best ``(s, m, local index)`` of every query of a block, int64 ``(n_q,)`` each.

    Vectorised over the queries (a few numpy calls per block, not per query).

    Args:
      rows: a host view of the block's bit-rows, uint32 ``(n_pixels + 1, J, 16)``
        (the last row all zero).
      ids: int32 ``(n_q, bucket)``, each query's active rows first, padded
        with the zero row.
      q_pop: int ``(n_q,)``, ``|Q|``.
      qi, si: int ``(n_cand,)``, the candidate (query, piece) pairs, sorted
        by query then piece; every piece of the block that may hold a
        query's winner must be listed. Piece ``g`` is the ``32 * piece``
        references from ``32 * piece * g`` (``piece`` words of each row; the
        default 16 is a segment of 512). A query without a pair overlaps no
        reference: every reference ties and its winner is local index 0
        (``S = 0``, ``M = 1``).
      pops: int32 ``(J * 512,)``, ``|R|`` in local reference order (0 for padding).
      rac: RAC denominators ``M = max(|R|, |Q|, 1)``, else ``M = 1``.
      piece: words per piece (dividing ``16 J``).

    The candidates' references are recounted from the rows (one gather of
    their 64-byte pieces and one unpack per at most ``_RECOUNT_PIECES``
    pieces) and ranked by float64 ``S / M``, which is exact (two different
    fractions with denominators below 2**26 differ by more than float64's
    resolution, equal ones round to the same double); the first maximum in
    (query, segment, position) order is the lowest index. Memory: 512 bytes
    per gathered piece word, at most ``_RECOUNT_PIECES`` pieces at a time.
    """
    n_q = ids.shape[0]
    q_pop = np.asarray(q_pop, np.int64)
    s_out = np.zeros(n_q, np.int64)
    m_out = np.ones(n_q, np.int64)
    i_out = np.zeros(n_q, np.int64)
    if len(qi) == 0:
        return s_out, m_out, i_out
    width = max(int(q_pop[qi].max()), 1)  # past each query's pixels: the zero row
    ids = ids[:, :width]
    step = max(1, _RECOUNT_PIECES // width)
    key = np.empty(len(qi), np.float64)
    s_c, m_c, pos = (np.empty(len(qi), np.int64) for _ in range(3))
    width_refs = 32 * piece
    rows = rows.reshape(rows.shape[0], -1, piece)  # a view: row words in reference order
    seg_pops = pops.reshape(-1, width_refs)
    for a in range(0, len(qi), step):
        q, g = qi[a : a + step], si[a : a + step]
        words = rows[ids[q], g[:, None]]  # (n, width, 16)
        bits = np.unpackbits(words.view(np.uint8), axis=-1, bitorder="little")
        s = bits.sum(axis=1, dtype=np.uint8 if width < 256 else np.int32).astype(np.int64)
        if rac:
            m = np.maximum(seg_pops[g], np.maximum(q_pop[q], 1)[:, None]).astype(np.int64)
            k = s / m
        else:
            m = np.ones_like(s)
            k = s.astype(np.float64)
        j = np.argmax(k, axis=1)  # first maximum: the lowest index of the piece
        r = np.arange(len(q))
        key[a : a + step], s_c[a : a + step], m_c[a : a + step] = k[r, j], s[r, j], m[r, j]
        pos[a : a + step] = width_refs * g + j
    new_query = np.r_[True, qi[1:] != qi[:-1]]
    starts = np.flatnonzero(new_query)
    q_max = np.maximum.reduceat(key, starts)
    at_max = np.where(key == q_max[np.cumsum(new_query) - 1], np.arange(len(qi)), len(qi))
    first = np.minimum.reduceat(at_max, starts)  # the first candidate at its query's maximum
    winners = qi[starts]
    s_out[winners], m_out[winners], i_out[winners] = s_c[first], m_c[first], pos[first]
    return s_out, m_out, i_out


def _host_top_k(rows, pixels, segs, pops, q_pop: int, n_valid: int, k: int, *, rac: bool):
    """Exact ``k`` best ``(s, m, local index)`` arrays over the references of ``segs``.

    As :func:`batch_best` (the same recount and float64 ranking), in rank order:
    higher ``S / M`` first, ties -> lower index; references at or past
    ``n_valid`` (the padding of the last block) are left out.
    """
    s = recount(rows, pixels, segs).reshape(-1).astype(np.int64)
    local = (SEGMENT * segs[:, None].astype(np.int64) + np.arange(SEGMENT)).reshape(-1)
    m = _denominators(pops, segs, q_pop).reshape(-1) if rac else np.ones_like(s)
    keep = local < n_valid
    return ranking.host_rank(s[keep], m[keep], local[keep], k)


def _lowest_outside(segs: np.ndarray, n_valid: int, k: int) -> np.ndarray:
    """The ``k`` lowest local indices below ``n_valid`` outside the segments ``segs`` (int64)."""
    outside = np.ones(-(-n_valid // SEGMENT), bool)
    outside[segs] = False
    first = np.flatnonzero(outside)[: -(-k // SEGMENT) + 1]  # enough whole segments for k
    local = (SEGMENT * first[:, None] + np.arange(SEGMENT)).reshape(-1)
    return local[local < n_valid][:k].astype(np.int64)


def _rank_host_top_k(launched, ids, q_pop, index: TransposedIndex, k: int, *, rac: bool):
    """The exact ``k`` best of a query block, ranked on the host (CPU indexes).

    Per block and query the candidate segments are those whose filter maximum
    reaches the ``k``-th largest maximum less the filter's slack: ``k``
    segments each hold a reference of at least that key, so the ``k``-th
    best reference does too, and every one of the ``k`` best lies in such a
    segment (the argument of :func:`_resolve_one`, with the ``k``-th maximum
    for the first). When fewer than ``k`` segments have a positive maximum,
    those are the candidates and the rest of the ``k`` are the lowest
    indices outside them (all at key 0). They are recounted and ranked
    exactly; the block lists merge in rank order. Returns ``(s, m, idx)``,
    int64 numpy ``(n_q, k)`` each.
    """
    n_q = ids.shape[0]
    slack = np.float32(FILTER_SLACK if rac else 0.0)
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
            # fewer than kk segments with a positive key: those are recounted, and
            # the rest of the k come from key 0, where the lowest indices win
            segs = np.flatnonzero(seg[q] > 0 if v <= 0 else seg[q] >= v - v * slack)
            pixels = ids[q, : q_pop[q]]
            s, m, local = _host_top_k(
                rows_h, pixels, segs, pops_h, int(q_pop[q]), n_valid, k, rac=rac
            )
            if v <= 0:
                fill = _lowest_outside(segs, n_valid, k)
                fill_m = np.maximum(pops_h[fill], max(int(q_pop[q]), 1)) if rac else 1
                s = np.concatenate([s, np.zeros_like(fill)])
                m = np.concatenate([m, np.ones_like(fill) * fill_m])
                local = np.concatenate([local, fill])
            new = (s, m, start + local)
            merged = [np.concatenate([a, x]) for a, x in zip(lists[q], new, strict=True)]
            lists[q] = list(ranking.host_rank(*merged, k))
    return tuple(np.stack(col) for col in zip(*lists, strict=True))


_IN_FLIGHT = 8  # query blocks whose filters are dispatched ahead of the host ranking
_to_device = jax.jit(lambda idx, score: (idx, score))  # both results in one dispatch


def _match_host(jobs, index: TransposedIndex, *, rac: bool, n_query: int, k=None, model=None):
    """Host-ranked exact winners of ``jobs`` (``(members, ids, q_pop)`` query blocks), pipelined.

    The filters of up to ``_IN_FLIGHT`` blocks are dispatched ahead, so the
    device counts the next queries while the host ranks the current ones.
    Returns numpy ``(s, m, idx)`` int64, each ``(n_query,)`` or ``(n_query, k)``.
    """
    shape = (n_query,) if k is None else (n_query, k)
    out = tuple(np.zeros(shape, np.int64) for _ in range(3))
    queue = collections.deque()
    for job in itertools.chain(jobs, [None] * _IN_FLIGHT):
        if job is not None:
            members, ids, q_pop = job
            queue.append((members, ids, q_pop, _launch_host(ids, q_pop, index, rac=rac)))
        if queue and (job is None or len(queue) > _IN_FLIGHT):
            members, ids, q_pop, launched = queue.popleft()
            if k is None:
                best = _rank_host(launched, ids, q_pop, index, rac=rac, model=model)
            else:
                best = _rank_host_top_k(launched, ids, q_pop, index, k, rac=rac)
            for o, b in zip(out, best, strict=True):
                o[members] = b[: len(members)]
    return out


def _results(best, q_pop, *, rac: bool, k):
    """``(indices, scores)`` as JAX arrays from exact host winners ``best = (s, m, idx)``."""
    s, m, idx = best
    idx, score = idx.astype(np.int32), ranking.host_scores(s, m, q_pop, rac=rac)
    if len(idx) == 1 and k is None:  # one dispatch for both
        return _to_device(idx, score)
    # device_put: jnp.asarray compiled a small program per new query count (~25 ms each)
    return jax.device_put(idx), jax.device_put(score)


# --------------------------------------------------------------------------- public entry


def transposed_match(
    queries_packed,
    index: TransposedIndex,
    *,
    rac: bool = True,
    k: int | None = None,
    query_batch: int | None = None,
    host_ranking: bool | None = None,
    frame_size=None,
    cost_model=None,
) -> tuple[jax.Array, jax.Array]:
    """Best reference for every query, via the transposed index (exact).

    Same semantics as :func:`flash_jax.flash_match`: identical indices and
    float32 scores (``S_w``, or ``S`` without RAC), ties -> lowest reference
    index, an empty query gets index 0 and score 0.

    Args:
      queries_packed: uint32 ``(n_query, n_words)`` packed query frames.
      index: a :class:`TransposedIndex` from :func:`build_transposed_index`.
      rac: apply Reference Activity Compensation (default True).
      k: None for the single best match; an int for the ``k`` best
        in rank order, as :func:`flash_jax.flash_match` returns them (host
        ranking only, i.e. an index on CPU).
      query_batch: None (default): consecutive queries share one compiled
        call, padded to the largest bucket (padded active-pixel count) among
        them, as many as :func:`batch_size` allows for this index (on large
        blocks that is one query per call; the measurements behind the bound:
        ``experiments/results/search_regimes/notes.md``). An int: at most
        this many queries per call, grouped by bucket. A call's query count
        is padded to 1, 8, 16, 32 or a larger power of two, so calls compile
        once per (bucket, size); with the host ranking the next calls are
        dispatched while the host ranks the current one.
      host_ranking: where the exact ranking of the filtered candidates runs
        (the counting and the filter always run on the index's device).
        None (default): on the host when the index lives on CPU, else on
        the device; False forces the device ranking (any backend); True
        forces the host ranking (CPU indexes only: it reads the bit-rows
        through a zero-copy view). Both are exact and return identical
        results; the host ranking skips the device ranking program and its
        per-op overhead.
      frame_size: the queries' ``(width, height)`` when known (ValueError
        if the index was built for another one).
      cost_model: optional :class:`flash_jax.search.CostModel`: decides, for
        a block whose candidates spread over many segments, whether the host
        recount or the device passes rank it (both exact); None uses
        :func:`flash_jax.search.measured_model` (measured once per process,
        when first needed).

    Returns:
      ``(indices, scores)``: int32 and float32 ``(n_query,)`` (``(n_query,
      k)`` with ``k``), ``indices[query]`` into the references.

    Raises:
      TypeError: non-uint32 queries, ``index`` not a TransposedIndex,
        ``rac`` not a bool, ``host_ranking`` not None or a bool.
      NotImplementedError: ``k`` with the device ranking.
      ValueError: wrong shape, word count different from the index's, padding
        bits set past ``index.n_pixels``, invalid ``query_batch``, ``k``
        not in ``1 .. n_refs``, ``host_ranking=True`` with an index off the
        CPU.
    """
    prepared = _prepare_queries(
        queries_packed, index, k=k, query_batch=query_batch,
        host_ranking=host_ranking, frame_size=frame_size, rac=rac,
    )  # fmt: skip
    if isinstance(prepared[0], jax.Array):  # no queries: the empty result
        return prepared
    rac, k, host, jobs, q_pop = prepared
    n_query = len(q_pop)
    if host:
        best = _match_host(jobs, index, rac=rac, n_query=n_query, k=k, model=cost_model)
        return _results(best, q_pop, rac=rac, k=k)
    out_idx = np.zeros(n_query, np.int32)
    out_score = np.zeros(n_query, np.float32)
    for members, ids, blk_pop in jobs:
        _, (i, s) = _search_device(ids, blk_pop, index, rac=rac)
        if len(jobs) == 1 and len(members) == n_query:  # one block, queries in order
            return (i, s) if i.shape[0] == n_query else (i[:n_query], s[:n_query])
        out_idx[members] = np.asarray(i)[: len(members)]
        out_score[members] = np.asarray(s)[: len(members)]
    return jnp.asarray(out_idx), jnp.asarray(out_score)


def _prepare_queries(queries_packed, index, *, k, query_batch, host_ranking, frame_size, rac):
    """Checked queries as jobs: ``(rac, k, host, jobs, q_pop)``, or the empty result."""
    if not isinstance(index, TransposedIndex):
        raise TypeError(
            f"index must be a TransposedIndex (see build_transposed_index), got {type(index)}"
        )
    rac = check_flag("rac", rac)
    queries = np.asarray(check_packed("queries_packed", queries_packed))
    check_same_words(queries.shape[1], index.frame_words, "the index has", index.frame_size)
    check_frame_size(frame_size, index.frame_size)
    k = None if k is None else check_top_k(k, index.n_refs)
    if query_batch is not None:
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
            "top-k on the transposed index needs the host ranking (an index on CPU); "
            "use flash_jax.flash_match for top-k on other devices"
        )
    n_query = queries.shape[0]
    if n_query == 0:
        shape = (0,) if k is None else (0, k)
        return jnp.zeros(shape, jnp.int32), jnp.zeros(shape, jnp.float32)
    check_padding("queries", queries, index.n_pixels, index.frame_size)
    q_pop, q_rows, pixels = active_pixels(queries)
    if n_query == 1:  # the latency path: no grouping
        ids = np.full((1, bucket(int(q_pop[0]))), index.n_pixels, np.int32)
        ids[0, : len(pixels)] = pixels
        jobs = [(np.zeros(1, np.int64), ids, q_pop)]
    elif query_batch is None:
        jobs = ordered_blocks(q_pop, q_rows, pixels, index.n_pixels, batch_size(index))
    else:
        jobs = _query_blocks(q_pop, q_rows, pixels, index.n_pixels, query_batch)
    return rac, k, host, jobs, q_pop


MAX_BATCH = 64  #: most queries per compiled call with the default ``query_batch``
BATCH_REFS = 1 << 21  #: most (queries x block references) per compiled call, by default
_MIN_PAD = 8  # batched calls are padded to at least this many queries (fewer shapes)


def batch_size(index: TransposedIndex) -> int:
    """Queries per compiled call with the default ``query_batch``: a power of two.

    The largest power of two up to :data:`MAX_BATCH` whose product with the
    block size stays within :data:`BATCH_REFS` (at least 1). The batched
    program's scratch, about a byte per reference and query per group of 15
    rows, then stays within a few MiB: beyond that, XLA:CPU's vmapped
    program ran 10x slower per query than one call per query (1.3x10^6
    references), while below it one call for 64 queries cost 1/15 of 64
    calls (18,879 references): ``experiments/results/online_latency``.
    """
    fit = max(1, BATCH_REFS // index.chunk)
    return min(MAX_BATCH, 1 << (fit.bit_length() - 1))


def batch_shapes(index: TransposedIndex, max_queries: int | None = None) -> tuple[int, ...]:
    """The query counts of the default batched calls for at most ``max_queries`` queries.

    What a warm-up compiles (one program per count and bucket): 1, then
    powers of two from ``min(8, top)`` up to ``top``, :func:`batch_size` (or
    the power of two at or above ``max_queries``, when smaller).
    """
    top = batch_size(index)
    if max_queries is not None:
        top = min(top, max(1, next_pow2(int(max_queries))))
    out = [1]
    size = min(_MIN_PAD, top)
    while 1 < size <= top:
        out.append(size)
        size *= 2
    return tuple(out)


def ordered_blocks(q_pop, q_rows, pixels, n_pixels: int, size: int):
    """Consecutive queries in blocks of at most ``size``, one call each (as
    :func:`_query_blocks` returns them): a block's rows are padded to its
    largest bucket and its query count to 1 or a power of two >= ``_MIN_PAD``
    (at most ``size``, a power of two)."""
    n_query = len(q_pop)
    starts = np.searchsorted(q_rows, np.arange(n_query + 1))
    rank = np.arange(len(q_rows)) - starts[q_rows]
    jobs = []
    for a in range(0, n_query, size):
        b = min(a + size, n_query)
        n = b - a
        pad = 1 if n == 1 else min(size, max(_MIN_PAD, next_pow2(n)))
        rows_b = bucket(int(q_pop[a:b].max()))
        ids = np.full((pad, rows_b), n_pixels, np.int32)
        lo, hi = starts[a], starts[b]
        ids[q_rows[lo:hi] - a, rank[lo:hi]] = pixels[lo:hi]
        blk_pop = np.zeros(pad, np.int32)
        blk_pop[:n] = q_pop[a:b]
        jobs.append((np.arange(a, b), ids, blk_pop))
    return jobs


def _query_blocks(q_pop, q_rows, pixels, n_pixels: int, query_batch: int):
    """Queries grouped by bucket into blocks of at most ``query_batch``: ``(members, ids,
    q_pop)`` each, ``ids`` int32 ``(size, bucket)`` padded with the zero row ``n_pixels``
    and ``size`` a power of two (padding queries have no active pixel)."""
    n_query = len(q_pop)
    buckets = np.array([bucket(int(k)) for k in q_pop])
    # position of each active pixel within its query's list
    rank = np.arange(len(q_rows)) - np.searchsorted(q_rows, np.arange(n_query))[q_rows]
    jobs = []
    for size_rows in np.unique(buckets):
        members = np.flatnonzero(buckets == size_rows)
        ids = np.full((n_query, int(size_rows)), n_pixels, np.int32)
        mine = buckets[q_rows] == size_rows
        ids[q_rows[mine], rank[mine]] = pixels[mine]
        ids = ids[members]
        for start in range(0, len(members), query_batch):
            block = members[start : start + query_batch]
            size = min(query_batch, next_pow2(len(block)))
            blk_ids, blk_pop = ids[start : start + query_batch], q_pop[block]
            if len(block) < size:
                fill = size - len(block)
                blk_ids = np.concatenate([blk_ids, np.full((fill, size_rows), n_pixels)])
                blk_pop = np.concatenate([blk_pop, np.zeros(fill, np.int32)])
            jobs.append((block, blk_ids.astype(np.int32), blk_pop))
    return jobs
