"""The XLA programs of the transposed index (:mod:`flash_jax.search.transposed`).

Counting (SWAR nibble and byte counters over a query's bit-rows), the RAC
filter's maxima per segment of 512 references, and the device ranking (the
first candidate segments ranked exactly with :mod:`flash_jax.search.ranking`,
then passes for strictly better candidates). The layouts and the filter's
guarantee are in the :mod:`flash_jax.search.transposed` docstring; the
measurements behind each choice in ``experiments/results/search_notes.md``.

Public inside the package: :func:`bucket`, :func:`position_refs`,
:func:`overlap_slices`, the
compiled programs ``filter_kernel``, ``count_kernel``, ``resolve_kernel``,
``better_kernel`` and the layout constants.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import ranking
from .checks import next_pow2
from .compiled import Compiled

_TRACE_COUNT = {"match": 0}  # kernel traces (compilations), read by the tests
FILTER_SLACK = 2.0**-8  #: relative width of the fp16 candidate filter (errors are < 2**-10)
INV_SCALE = 1024.0  #: fp16 inverse popcounts are scaled: 1024 / |R| stays a normal fp16
SEGMENT = 512  #: references per row segment: 16 words of 32, one 512-bit vector
_CAND_SEGMENTS = 16  # candidate segments of 512 references resolved exactly on the fast path


def position_refs(n_segments: int, xp=np):
    """Local reference index at each position ``[q, j, l]``: int32 ``(32, n_segments, 16)``."""
    q = xp.arange(32, dtype=np.int32)[:, None, None]
    j = xp.arange(n_segments, dtype=np.int32)[None, :, None]
    lane = xp.arange(16, dtype=np.int32)[None, None, :]
    h, y, s = q >> 4, (q >> 2) & 3, q & 3
    return 32 * (16 * j + lane) + 4 * (2 * y + h) + s


# --------------------------------------------------------------------------- vertical counting

NIBBLE_ROWS = 15  #: rows per 4-bit counter group (15 is the largest count a nibble holds)
BYTE_GROUPS = 16  #: nibble groups per byte counter (16 * 15 = 240 <= 255)
BYTE_ROWS = NIBBLE_ROWS * BYTE_GROUPS  #: buckets above this many rows count in int32
_GROUP_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16)  # then 32, 64, ... groups
_NIBBLE = 0x11111111
_LOW_NIBBLES = 0x0F0F0F0F


def bucket(k: int) -> int:
    """Padded row count for a query with ``k`` active pixels (a multiple of 15)."""
    groups = -(-max(int(k), 1) // NIBBLE_ROWS)
    for g in _GROUP_BUCKETS:
        if groups <= g:
            return g * NIBBLE_ROWS
    return next_pow2(groups) * NIBBLE_ROWS


def _nibble_group(rows, ids):
    """4-bit counters of up to 15 rows: uint32 ``(J, 4, 16)``.

    Element ``[j, s, l]`` holds, in nibble ``t``, how many of the rows ``ids``
    have bit ``4 t + s`` of word ``16 j + l`` set (3 ops per row per element).
    """
    shifts = jnp.arange(4, dtype=jnp.uint32).reshape(1, 4, 1)
    acc = None
    for i in range(ids.shape[0]):
        x = lax.dynamic_index_in_dim(rows, ids[i], 0, keepdims=False)  # (J, 16)
        t = (x[:, None, :] >> shifts) & jnp.uint32(_NIBBLE)
        acc = t if acc is None else acc + t
    return acc


def _byte_counts(rows, ids):
    """8-bit counters of up to 240 rows: uint32 ``(2, J, 4, 16)`` (even, odd nibbles).

    Byte ``y`` of ``[h, j, s, l]`` counts bit ``4 (2 y + h) + s`` of word ``16 j
    + l``. Each group of 15 rows is counted in nibbles (materialised first:
    letting XLA fuse them into the byte stage recomputes them per consumer).
    """
    groups = ids.shape[0] // NIBBLE_ROWS
    nibbles = [
        _nibble_group(rows, ids[g * NIBBLE_ROWS : (g + 1) * NIBBLE_ROWS]) for g in range(groups)
    ]
    nibbles = lax.optimization_barrier(jnp.stack(nibbles))  # (groups, J, 4, 16)
    low = nibbles[0] & jnp.uint32(_LOW_NIBBLES)
    high = (nibbles[0] >> 4) & jnp.uint32(_LOW_NIBBLES)
    for g in range(1, groups):
        low = low + (nibbles[g] & jnp.uint32(_LOW_NIBBLES))
        high = high + ((nibbles[g] >> 4) & jnp.uint32(_LOW_NIBBLES))
    return jnp.stack([low, high])


def _slices(counts):
    """``S`` as 32 int32 slices ``(J, 16)`` in position order, from either count layout.

    ``counts`` is ``(2, J, 4, 16)`` packed byte counters (:func:`_byte_counts`)
    or int32 ``(32, J, 16)`` (buckets above 240 rows).
    """
    if counts.ndim == 3:
        return [counts[q] for q in range(32)]
    out = []
    for h in range(2):
        for y in range(4):
            for s in range(4):
                out.append(((counts[h, :, s, :] >> (8 * y)) & 0xFF).astype(jnp.int32))
    return out


def _two_groups(rows, ids):
    """A bucket of one group padded with a second group of zero rows.

    Alone, the group was fused into its consumers by XLA:CPU and recomputed
    per slice (``experiments/results/search_notes.md``).
    """
    pad = jnp.full((NIBBLE_ROWS,), rows.shape[0] - 1, ids.dtype)
    return jnp.concatenate([ids, pad])


def _counts(rows, ids, *, pad: bool = True):
    """The query's overlap counts with one block (see :func:`_slices` for the layouts).

    ``pad``: a one-group bucket gets a second group of zero rows (the last row
    of ``rows`` must then be the zero row; :func:`_two_groups`).
    """
    if pad and ids.shape[0] == NIBBLE_ROWS:
        ids = _two_groups(rows, ids)
    if ids.shape[0] <= BYTE_GROUPS * NIBBLE_ROWS:
        return _byte_counts(rows, ids)
    # more than 240 rows: blocks of 240 rows, byte counts widened to int32 and summed
    block = BYTE_GROUPS * NIBBLE_ROWS

    def body(i, acc):
        part = _byte_counts(rows, lax.dynamic_slice_in_dim(ids, i * block, block))
        return acc + jnp.stack(_slices(part))

    first = jnp.stack(_slices(_byte_counts(rows, ids[:block])))
    return lax.fori_loop(1, ids.shape[0] // block, body, first)


def overlap_slices(rows, ids):
    """``S`` of one query against every column of ``rows``: 32 int32 slices ``(J, 16)``.

    ``rows`` ``(n_rows, J, 16)`` with an all-zero last row; ``ids`` the
    query's rows padded with that zero row to a bucket (:func:`bucket`).
    Slice ``q``, element ``[j, l]`` is column (reference) ``position_refs(J)[q,
    j, l]``. The SWAR counting of the transposed index (:func:`_counts`).
    """
    return _slices(_counts(rows, ids))


def _nibble_slices(nibbles):
    """``S`` as 32 int32 slices ``(J, 16)`` in position order, straight from the nibble groups.

    ``nibbles`` is ``(groups, J, 4, 16)`` (:func:`_nibble_group` stacked); slice
    ``q = 16 h + 4 y + s`` sums nibble ``2 y + h`` of ``[g, :, s, :]`` over the
    groups. For a few groups this is cheaper than the byte stage of
    :func:`_byte_counts`, which XLA:CPU runs as a slow loop of its own
    (``experiments/results/search_notes.md``).
    """
    out = []
    for h in range(2):
        for y in range(4):
            for s in range(4):
                shift = 4 * h + 8 * y
                acc = None
                for g in range(nibbles.shape[0]):
                    t = (nibbles[g, :, s, :] >> shift) & jnp.uint32(0xF)
                    acc = t if acc is None else acc + t
                out.append(acc.astype(jnp.int32))
    return out


_DIRECT_GROUPS = 4  # nibble groups (60 rows) up to which the filter skips the byte stage


def _filter_one(rows, ids, inv, q_pop, *, rac: bool):
    groups = ids.shape[0] // NIBBLE_ROWS
    if groups == 1:
        ids, groups = _two_groups(rows, ids), 2
    if groups <= _DIRECT_GROUPS:
        nibbles = [
            _nibble_group(rows, ids[g * NIBBLE_ROWS : (g + 1) * NIBBLE_ROWS]) for g in range(groups)
        ]
        s_list = _nibble_slices(lax.optimization_barrier(jnp.stack(nibbles)))
    else:
        s_list = _slices(_counts(rows, ids))
    return _cells_one(s_list, inv, q_pop, rac=rac)


def _filter_impl(rows, ids, inv, q_pop, *, rac: bool):
    """The filter's segment maxima only, float32 ``(n_q, J)`` (for the host ranking)."""
    _TRACE_COUNT["match"] += 1  # runs at trace time only: counts compilations
    one = functools.partial(_filter_one, rac=rac)
    return jax.vmap(one, (None, 0, None, 0))(rows, ids, inv, q_pop)


def _count_impl(rows, ids):
    """The counts of a block of queries ``ids (n_q, bucket)``: ``(n_q, ...)`` (:func:`_slices`).

    Only the device ranking's passes over the whole block need them.
    """
    _TRACE_COUNT["match"] += 1  # runs at trace time only: counts compilations
    return jax.vmap(_counts, (None, 0))(rows, ids)


# --------------------------------------------------------------------------- exact ranking


def _chain(op, xs):
    """``op`` folded over equal-shape arrays: one elementwise loop, materialised.

    The barrier keeps XLA from fusing the loop into the reduction that
    consumes it (a fused reduction runs several times slower on CPU).
    """
    out = xs[0]
    for x in xs[1:]:
        out = op(out, x)
    return lax.optimization_barrier(out)


def _keys(s_list, inv, q_pop):
    inv_q = jnp.float32(INV_SCALE) / jnp.maximum(q_pop, 1).astype(jnp.float32)
    return [
        s.astype(jnp.float32) * jnp.minimum(inv[q].astype(jnp.float32), inv_q)
        for q, s in enumerate(s_list)
    ]


def _fold_lanes(op, cell):
    """``op`` folded over the 16 lanes of ``(J, 16)`` by pairwise halving: ``(J,)``.

    (Folding the strided lane slices one by one made the filter program
    slower on XLA:CPU: ``experiments/results/search_notes.md``.)
    """
    while cell.shape[-1] > 1:
        half = cell.shape[-1] // 2
        cell = op(cell[..., :half], cell[..., half:])
    return cell[..., 0]


def _cells_one(s_list, inv, q_pop, *, rac: bool):
    """The filter key's maxima: float32 ``(J,)`` per segment of 512 references.

    ``s_list``: the 32 slices of ``S`` (:func:`_slices`). Elementwise chains
    only (over the 32 slices, then over the 16 lanes); the reductions over
    them run in the next program: fused into a reduction, XLA:CPU ran these
    loops scalar (~5x slower).
    """
    keys = _keys(s_list, inv, q_pop) if rac else [s.astype(jnp.float32) for s in s_list]
    cell = _chain(jnp.maximum, keys)  # (J, 16)
    return _fold_lanes(jnp.maximum, cell)


def _first_true(mask, size: int):
    """The first ``size`` indices where ``mask`` is set, ascending (padded with the last
    index), and how many are set. A log-depth prefix sum and a scatter: ``jnp.nonzero``
    (and ``lax.top_k``) took ~0.1 ms more on CPU for 2,540 segments."""
    n = mask.shape[0]
    rank = lax.associative_scan(jnp.add, mask.astype(jnp.int32)) - 1
    slot = jnp.where(mask & (rank < size), rank, size)
    sel = jnp.full((size + 1,), n - 1, jnp.int32).at[slot].set(jnp.arange(n, dtype=jnp.int32))
    return sel[:size], rank[-1] + 1


def _resolve_one(seg_max, eligible, floor, rows, ids, pops, inv, q_pop, *, rac: bool, wide: bool):
    """Exact best candidate ``(s, m, local index)`` of one query in the first candidate segments.

    Candidates pass the float filter (``key >= thr``, ``thr`` from the block's
    maximum ``k_max``) and, when ``floor = (s, m)`` is given, rank strictly
    above it; only segments with ``eligible`` set (all when None) are looked
    at. The first ``_CAND_SEGMENTS`` candidate segments (ascending) are
    recounted from the query's bit-rows ``rows[ids]`` (a few thousand words:
    cheaper than writing and reading the whole block's counts) with each
    position's reference index, and the exact winner among
    them (ties -> lowest index) is found by integer cross-multiplication
    (:func:`_best_by_index`). ``complete`` is False when more segments held
    candidates: a later segment can then still hold a
    *strictly* better reference (a tie there has a higher index), which
    :func:`_better_segments` finds. Without RAC the key is ``S`` itself (exact
    in float32).

    Returns ``((s, m, r), complete, thr)``.
    """
    n_seg = seg_max.shape[0]
    k_max = jnp.max(seg_max)
    thr = k_max - k_max * jnp.float32(FILTER_SLACK if rac else 0.0)
    cand = seg_max >= thr
    if eligible is not None:
        cand = cand & eligible
    size = min(_CAND_SEGMENTS, n_seg)
    sel, n_cand = _first_true(cand, size)
    complete = n_cand <= size
    # the candidate segments recounted, in position order, with each position's reference
    # index (reordering these small arrays cost more in XLA:CPU's per-op overhead than the work)
    sub_rows = rows[ids[:, None], sel[None, :]]  # (bucket, size, 16)
    sub_counts = _counts(sub_rows, jnp.arange(ids.shape[0]), pad=False)
    s_sub = jnp.stack(_slices(sub_counts)).reshape(-1)
    refs = (SEGMENT * sel[None, :, None] + position_refs(1, jnp)).reshape(-1)
    if rac:
        m_sub = jnp.maximum(jnp.maximum(pops[:, sel].reshape(-1), q_pop), 1)
        inv_q = jnp.float32(INV_SCALE) / jnp.maximum(q_pop, 1).astype(jnp.float32)
        inv_sub = jnp.minimum(inv[:, sel].reshape(-1).astype(jnp.float32), inv_q)
        key_sub = s_sub.astype(jnp.float32) * inv_sub
    else:
        m_sub = jnp.ones_like(s_sub)
        key_sub = s_sub.astype(jnp.float32)
    ok = key_sub >= thr
    if floor is not None:
        ok = ok & ranking.compare(s_sub, m_sub, floor[0], floor[1], wide=wide)[0]
    s_c, m_c, r_c = ranking.best_by_index(jnp.where(ok, s_sub, -1), m_sub, refs, wide=wide)
    if floor is not None:  # nothing strictly better than the floor: it stays the best
        none = s_c < 0
        s_c, m_c, r_c = (jnp.where(none, f, x) for f, x in zip(floor, (s_c, m_c, r_c), strict=True))
    zero = k_max <= 0  # no overlap anywhere: every reference ties, the first one wins
    s_c = jnp.where(zero, 0, s_c)
    m_c = jnp.where(zero, 1, m_c)
    r_c = jnp.where(zero, 0, r_c)
    return (s_c, m_c, r_c), zero | complete, thr


def _better_segments(counts, pops, inv, q_pop, thr, cand, *, rac: bool, wide: bool):
    """bool ``(J,)``: segments holding a filter candidate strictly better than ``cand``.

    Elementwise chains only (one pass over the block, split over the cores).
    """
    s_list = _slices(counts)
    if rac:
        keys = _keys(s_list, inv, q_pop)
        m_list = [jnp.maximum(jnp.maximum(pops[q], q_pop), 1) for q in range(32)]
    else:
        keys = [s.astype(jnp.float32) for s in s_list]
        m_list = [jnp.ones_like(s) for s in s_list]
    s_c, m_c, _ = cand
    hits = [
        (k >= thr) & ranking.compare(s, m, s_c, m_c, wide=wide)[0]
        for k, s, m in zip(keys, s_list, m_list, strict=True)
    ]
    cell = _chain(jnp.logical_or, hits)  # (J, 16)
    return _fold_lanes(jnp.logical_or, cell)


def _resolve_impl(
    best, seg_max, eligible, floor, rows, ids, pops, inv, q_pop, start, *, rac: bool, wide: bool
):
    """A block's candidates for a query block, merged into ``best``: see :func:`_resolve_one`.

    Returns ``(cand, all complete, thr, merged best, (idx, score))``.
    """
    _TRACE_COUNT["match"] += 1  # runs at trace time only: counts compilations
    one = functools.partial(_resolve_one, rac=rac, wide=wide)
    axes = (
        0,
        None if eligible is None else 0,
        None if floor is None else 0,
        None,
        0,
        None,
        None,
        0,
    )
    cand, complete, thr = jax.vmap(one, axes)(seg_max, eligible, floor, rows, ids, pops, inv, q_pop)
    s, m, r = cand
    new = (s, m, jnp.where(s >= 0, start + r, ranking.INVALID_INDEX))
    merged = ranking.keep_better(best, new, wide=wide)
    s, m, idx = merged
    return cand, jnp.all(complete), thr, merged, (idx, ranking.scores(s, m, q_pop, rac=rac))


def _better_impl(counts, pops, inv, q_pop, thr, cand, *, rac: bool, wide: bool):
    _TRACE_COUNT["match"] += 1  # runs at trace time only: counts compilations
    one = functools.partial(_better_segments, rac=rac, wide=wide)
    return jax.vmap(one, (0, None, None, 0, 0, 0))(counts, pops, inv, q_pop, thr, cand)


count_kernel = Compiled(_count_impl)
filter_kernel = Compiled(_filter_impl, ("rac",))
resolve_kernel = Compiled(_resolve_impl, ("rac", "wide"))
better_kernel = Compiled(_better_impl, ("rac", "wide"))


@functools.lru_cache(maxsize=32)
def initial_best(n_q: int):
    """The running best before any block (immutable device arrays, so cached)."""
    return ranking.initial_best(n_q)


def recount(rows, pixels: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """``S`` of every reference of the segments ``segs``: ``(len(segs), 512)``, reference order.

    Recounted from the bit-rows of the query's active ``pixels`` (a host view
    of the block, ``(n_pixels + 1, J, 16)``): bit ``i`` of word ``16 j + l``
    is reference ``512 j + 32 l + i``. Summed in the narrowest type that
    holds ``len(pixels)`` (casting to int32 while summing was 4x slower).
    """
    words = rows[pixels[:, None], segs]  # (k, n, 16) uint32
    bits = np.unpackbits(words.view(np.uint8), axis=-1, bitorder="little")  # (k, n, 512)
    return bits.sum(axis=0, dtype=np.uint8 if len(pixels) < 256 else np.int32)
