"""Count-frame distance kernels: SAD, SAD over a pixel subset, and Zoom.

For a query count frame ``Q`` and a reference ``R`` (``(H, W)`` counts, see
:func:`flash_jax.frames.count_frames`), over the pixels ``P`` of the prepared
database (all ``H * W`` pixels, or a fixed subset picked by
:mod:`flash_jax.pixel_selection`):

* **SAD** ``D = sum_{p in P} |Q_p - R_p|``;
* **Zoom** (masked SAD) ``D = sum_{p in P, Q_p > 0} |Q_p - R_p|``, i.e. over
  the query's active pixels ``Omega_Q``; with RAC its score is
  ``D * w'``, ``w' = |R| / |Q|`` if ``|R| >= |Q|`` else 1, where ``|.|`` is the
  number of active pixels of the *whole* frame. Equivalently
  ``D * max(|R|, |Q|) / |Q|``; for one query the ranking is that of the
  integer ``D * max(|R|, |Q|)``. An empty query has ``D = 0`` everywhere.

Distances are **lower is better**; ties go to the lowest reference index
(also across chunk boundaries), so an empty Zoom query gets index 0.

Exactness: ``D`` is an exact int32 (the public functions check that
``n_pixels * max_count < 2**31``); the Zoom key ``D * max(|R|, |Q|)`` (up to
``2**48``) is formed as an exact 64-bit product of two uint32 limbs and
compared lexicographically, so ranking never goes through a float. The
returned *scores* are float32 (exact for integer distances below ``2**24``).

Memory: the database stays in its compact dtype (uint8 or uint16; counts that
did not fit saturated when the frames were made) and is laid out once in
pixel-major chunks ``(n_chunks, n_pixels, chunk)`` (:func:`prepare_counts`);
each chunk is widened to int32 inside the kernel only. A ``lax.scan`` over
chunks carries each query's running best (pipelined: step ``c`` computes the
distances of chunk ``c`` and reduces those of chunk ``c - 1``: XLA:CPU runs
the distance loop scalar when it is fused into the reduction, and twice when a
running best is carried elementwise), so scratch is O(query_batch x chunk).
A short last query batch is padded and the last chunk masked: repeated calls
of the same shapes never recompile.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .search.checks import check_chunk, check_positive, check_top_k, next_pow2

__all__ = [
    "COUNT_DTYPES",
    "PreparedCounts",
    "count_match",
    "prepare_counts",
]

#: Dtypes accepted for count frames (see :func:`flash_jax.frames.count_frames`).
COUNT_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16))

_INVALID_INDEX = np.iinfo(np.int32).max
_U32_MAX = 0xFFFFFFFF
_INT32_LIMIT = 1 << 31
_TRACE_COUNT = {"count_search": 0}


@dataclass(frozen=True)
class PreparedCounts:
    """A count database laid out for :func:`count_match` (device arrays).

    Attributes:
      pixels: uint8/uint16 ``(n_chunks, n_pixels, chunk)``: the counts of the
        selected pixels, pixel-major chunks, zero-padded (clipped at ``clip``).
      active: int32 ``(n_chunks, chunk)``: ``|R|``, active pixels of the whole
        reference frame (before any pixel selection or clipping).
      n_refs: number of real references (the rest of the last chunk is padding).
      frame_shape: ``(H, W)`` of the frames the database was built from.
      pixel_index: int64 ``(n_pixels,)`` flat (row-major) indices of the
        selected pixels, or None for all pixels.
      clip: counts were clipped at this value (queries are clipped alike), or None.
      max_count: largest stored count (for the int32 overflow check).
    """

    pixels: jax.Array
    active: jax.Array
    n_refs: int
    frame_shape: tuple[int, int]
    pixel_index: np.ndarray | None
    clip: int | None
    max_count: int

    @property
    def n_pixels(self) -> int:
        """Pixels compared per frame."""
        return int(self.pixels.shape[1])

    @property
    def chunk(self) -> int:
        """References per scan step."""
        return int(self.pixels.shape[2])


def check_count_frames(name: str, frames) -> np.ndarray:
    """Validate count frames ``(n, H, W)`` uint8/uint16; return them as numpy (no copy)."""
    if not hasattr(frames, "dtype") or not hasattr(frames, "shape"):
        frames = np.asarray(frames)
    if np.dtype(frames.dtype) not in COUNT_DTYPES:
        raise TypeError(
            f"{name} must be count frames of dtype uint8 or uint16 (see "
            f"flash_jax.count_frames(..., dtype=np.uint8)), got dtype {frames.dtype}"
        )
    if frames.ndim != 3:
        raise ValueError(f"{name} must have shape (n, H, W), got {tuple(frames.shape)}")
    if frames.shape[1] == 0 or frames.shape[2] == 0:
        raise ValueError(f"{name} have empty frames of shape {tuple(frames.shape[1:])}")
    return np.asarray(frames)


def prepare_counts(
    refs,
    *,
    pixel_index=None,
    clip: int | None = None,
    ref_chunk: int = 1024,
) -> PreparedCounts:
    """Lay a count database out for :func:`count_match` (once; reuse it).

    Works chunk by chunk in the frames' own dtype: the database is never
    widened as a whole (peak memory: the input plus its laid-out copy, about
    ``n_ref * n_pixels`` bytes each at uint8).

    Args:
      refs: uint8/uint16 ``(n_ref, H, W)`` reference count frames.
      pixel_index: optional int ``(n_pixels,)`` flat row-major indices
        ``y * W + x`` of the pixels to compare (default: all ``H * W``).
      clip: clip counts at this value (None: no clipping).
      ref_chunk: references per scan step, a power of two (memory per step
        is ``query_batch * ref_chunk * 4`` bytes of int32 distances).

    Returns:
      A :class:`PreparedCounts` on the default device.

    Raises:
      TypeError: wrong dtype. ValueError: empty database, bad shape, bad
      pixel indices, bad ``clip`` or ``ref_chunk``.
    """
    refs = check_count_frames("reference frames", refs)
    n_refs, h, w = refs.shape
    if n_refs == 0:
        raise ValueError("the reference database is empty")
    ref_chunk = check_chunk(ref_chunk)
    clip = _check_clip(clip)
    if pixel_index is not None:
        pixel_index = np.asarray(pixel_index)
        if pixel_index.ndim != 1 or not np.issubdtype(pixel_index.dtype, np.integer):
            raise ValueError(f"pixel_index must be a 1-D integer array, got {pixel_index!r}")
        if pixel_index.size == 0:
            raise ValueError("pixel_index selects no pixel")
        if pixel_index.min() < 0 or pixel_index.max() >= h * w:
            raise ValueError(f"pixel_index must lie in [0, {h * w}) for {w}x{h} frames")
        pixel_index = pixel_index.astype(np.int64)
    chunk = int(min(ref_chunk, next_pow2(n_refs)))
    n_chunks = -(-n_refs // chunk)
    n_sel = h * w if pixel_index is None else pixel_index.size
    flat = refs.reshape(n_refs, h * w)
    layout = np.zeros((n_chunks, n_sel, chunk), dtype=refs.dtype)
    active = np.zeros((n_chunks, chunk), dtype=np.int32)
    max_count = 0
    for c in range(n_chunks):
        block = flat[c * chunk : (c + 1) * chunk]
        active[c, : block.shape[0]] = np.count_nonzero(block, axis=1)
        sel = block if pixel_index is None else block[:, pixel_index]
        if clip is not None:
            sel = np.minimum(sel, np.asarray(clip, dtype=sel.dtype))
        layout[c, :, : block.shape[0]] = sel.T
        max_count = max(max_count, int(sel.max()))
    _check_range(n_sel, max_count)
    return PreparedCounts(
        pixels=jnp.asarray(layout),
        active=jnp.asarray(active),
        n_refs=int(n_refs),
        frame_shape=(int(h), int(w)),
        pixel_index=pixel_index,
        clip=clip,
        max_count=max_count,
    )


def _check_clip(clip):
    if clip is None:
        return None
    if isinstance(clip, bool) or not isinstance(clip, int | np.integer) or clip < 1:
        raise ValueError(f"clip must be a positive integer or None, got {clip!r}")
    return int(min(clip, 65535))


def _check_range(n_pixels: int, max_count: int) -> None:
    if n_pixels * max_count >= _INT32_LIMIT:
        raise ValueError(
            f"distances over {n_pixels} pixels with counts up to {max_count} could overflow "
            "int32; clip the counts (clip=...) or use fewer pixels"
        )


def _select_queries(queries: np.ndarray, prepared: PreparedCounts):
    """Query pixels as int32 ``(n, n_pixels)`` and ``|Q|`` int32 ``(n,)`` (full frame)."""
    n = queries.shape[0]
    flat = queries.reshape(n, -1)
    q_active = np.count_nonzero(flat, axis=1).astype(np.int32)
    sel = flat if prepared.pixel_index is None else flat[:, prepared.pixel_index]
    if prepared.clip is not None:
        sel = np.minimum(sel, np.asarray(prepared.clip, dtype=sel.dtype))
    return sel.astype(np.int32), q_active


def count_match(
    queries,
    prepared: PreparedCounts,
    *,
    masked: bool = False,
    rac: bool = False,
    top_k: int | None = None,
    query_batch: int = 64,
) -> tuple[jax.Array, jax.Array]:
    """Best reference(s) for every query by SAD or Zoom (lower is better).

    Args:
      queries: uint8/uint16 ``(n_query, H, W)`` query count frames, the same
        ``(H, W)`` as the database.
      prepared: the database from :func:`prepare_counts`.
      masked: sum only over the query's active pixels (Zoom's ``D``).
      rac: rank by ``D * max(|R|, |Q|) / |Q|`` (Zoom's weight ``w'``); needs
        ``masked=True`` to be Zoom but is defined for either.
      top_k: None for the single best match; an int for the ``top_k`` best
        in rank order.
      query_batch: queries per compiled call; the last batch is padded.

    Returns:
      ``(indices, scores)``: int32 and float32, shape ``(n_query,)`` (or
      ``(n_query, top_k)``), best first. Scores are the distances ``D`` (or
      ``D * w'`` with ``rac``), lower is better.

    Raises:
      TypeError: wrong dtype or database type. ValueError: frame shape differs
      from the database's, bad ``top_k``/``query_batch``, overflow risk.
    """
    if not isinstance(prepared, PreparedCounts):
        raise TypeError(
            f"prepared must be a PreparedCounts from prepare_counts, got {type(prepared).__name__}"
        )
    queries = check_count_frames("query frames", queries)
    qh, qw = queries.shape[1:]
    h, w = prepared.frame_shape
    if (qh, qw) != (h, w):
        raise ValueError(
            f"query frames are {qw}x{qh} (WxH) but the database was built for {w}x{h} frames"
        )
    k = check_top_k(top_k, prepared.n_refs)
    query_batch = check_positive("query_batch", query_batch)
    n_query = queries.shape[0]
    out_shape = (n_query,) if top_k is None else (n_query, int(k))
    if n_query == 0:
        return jnp.zeros(out_shape, jnp.int32), jnp.zeros(out_shape, jnp.float32)
    q_pixels, q_active = _select_queries(queries, prepared)
    _check_range(prepared.n_pixels, max(prepared.max_count, int(q_pixels.max())))
    batch = int(min(query_batch, n_query))
    n_refs = jnp.int32(prepared.n_refs)
    indices, scores = [], []
    for start in range(0, n_query, batch):
        block = q_pixels[start : start + batch]
        act = q_active[start : start + batch]
        valid = block.shape[0]
        if valid < batch:
            block = np.concatenate([block, np.zeros((batch - valid, block.shape[1]), np.int32)])
            act = np.concatenate([act, np.zeros(batch - valid, np.int32)])
        idx, score = _count_search(
            jnp.asarray(block),
            jnp.asarray(act),
            prepared.pixels,
            prepared.active,
            n_refs,
            masked=bool(masked),
            rac=bool(rac),
            top_k=int(k),
        )
        indices.append(idx[:valid])
        scores.append(score[:valid])
    return (
        jnp.concatenate(indices).reshape(out_shape),
        jnp.concatenate(scores).reshape(out_shape),
    )


# --------------------------------------------------------------------------- exact ranking


def _mul_wide(a, b):
    """Exact ``a * b`` of uint32 arrays as ``(hi, lo)`` uint32 (``a * b = hi * 2**32 + lo``)."""
    a0, a1 = a & 0xFFFF, a >> 16
    b0, b1 = b & 0xFFFF, b >> 16
    p00, p01, p10, p11 = a0 * b0, a0 * b1, a1 * b0, a1 * b1
    mid = (p00 >> 16) + (p01 & 0xFFFF) + (p10 & 0xFFFF)  # < 3 * 2**16
    lo = (p00 & 0xFFFF) | (mid << 16)
    hi = p11 + (p01 >> 16) + (p10 >> 16) + (mid >> 16)
    return hi, lo


def _better(a, b):
    """True where candidate ``a = (hi, lo, idx)`` ranks before ``b`` (smaller key, then index)."""
    return (a[0] < b[0]) | ((a[0] == b[0]) & ((a[1] < b[1]) | ((a[1] == b[1]) & (a[2] < b[2]))))


def _tree_best(cand):
    """Best candidate along the last axis (length a power of two) by pairwise halving."""
    while cand[0].shape[-1] > 1:
        h = cand[0].shape[-1] // 2
        lo = tuple(x[..., :h] for x in cand)
        hi = tuple(x[..., h:] for x in cand)
        take = _better(lo, hi)
        cand = tuple(jnp.where(take, x, y) for x, y in zip(lo, hi, strict=True))
    return tuple(x[..., 0] for x in cand)


def _top_k(cand, k: int):
    """The k best candidates in rank order, each ``(k,)``: one 3-key sort (key, then index)."""
    return tuple(x[:k] for x in lax.sort(cand, num_keys=3))


# --------------------------------------------------------------------------- the kernel


_PIXEL_BLOCK = 64  # pixels per unrolled block: ~30x faster than jnp.sum over the pixel axis


def _query_distances(q, chunk_pixels, *, masked: bool):
    """``D`` of one query ``q`` int32 ``(n_pixels,)`` against a chunk ``(n_pixels, chunk)``.

    A ``fori_loop`` over blocks of 64 pixels, each an unrolled chain of
    elementwise adds over pixel-major rows (vectorised across references);
    ``jnp.sum`` over the pixel axis compiled to a loop ~30x slower on CPU.
    """
    n_pixels, chunk = chunk_pixels.shape

    def term(qj, rj):
        d = jnp.abs(qj - rj.astype(jnp.int32))
        return jnp.where(qj > 0, d, 0) if masked else d

    def block(i, acc):
        qs = lax.dynamic_slice(q, (i * _PIXEL_BLOCK,), (_PIXEL_BLOCK,))
        rs = lax.dynamic_slice(chunk_pixels, (i * _PIXEL_BLOCK, 0), (_PIXEL_BLOCK, chunk))
        for j in range(_PIXEL_BLOCK):
            acc = acc + term(qs[j], rs[j])
        return acc

    n_blocks = n_pixels // _PIXEL_BLOCK
    acc = jnp.zeros((chunk,), jnp.int32)
    if n_blocks:
        acc = lax.fori_loop(0, n_blocks, block, acc)
    for j in range(n_blocks * _PIXEL_BLOCK, n_pixels):
        acc = acc + term(q[j], chunk_pixels[j])
    return acc


def _query_search(q, q_active, ref_pixels, ref_active, n_refs, *, masked, rac, top_k):
    """Running top-k of one query over all chunks: ``(idx, score)`` each ``()`` or ``(top_k,)``."""
    chunk = ref_pixels.shape[2]
    lane = jnp.arange(chunk, dtype=jnp.int32)

    def keys(d, r_active):
        d = d.astype(jnp.uint32)
        if not rac:
            return jnp.zeros_like(d), d
        return _mul_wide(d, jnp.maximum(r_active, q_active).astype(jnp.uint32))

    def reduce(best, d, r_active, idx):
        hi, lo = keys(d, r_active)
        valid = idx < n_refs
        cand = (
            jnp.where(valid, hi, jnp.uint32(_U32_MAX)),
            jnp.where(valid, lo, jnp.uint32(_U32_MAX)),
            jnp.where(valid, idx, jnp.int32(_INVALID_INDEX)),
        )
        if top_k == 1:
            new = _tree_best(cand)
            keep = _better(best, new)
            return tuple(jnp.where(keep, x, y) for x, y in zip(best, new, strict=True))
        return _top_k(
            tuple(jnp.concatenate([x, y]) for x, y in zip(best, cand, strict=True)), top_k
        )

    def step(carry, xs):
        best, prev_d, prev_active, prev_idx = carry
        pixels, active, c = xs
        d = _query_distances(q, pixels, masked=masked)
        best = reduce(best, prev_d, prev_active, prev_idx)
        return (best, d, active, c * chunk + lane), None

    shape = () if top_k == 1 else (top_k,)
    best0 = (
        jnp.full(shape, _U32_MAX, jnp.uint32),
        jnp.full(shape, _U32_MAX, jnp.uint32),
        jnp.full(shape, _INVALID_INDEX, jnp.int32),
    )
    # chunk "-1": all invalid (index past n_refs), so the first reduction is a no-op.
    init = (
        best0,
        jnp.zeros((chunk,), jnp.int32),
        jnp.zeros((chunk,), jnp.int32),
        jnp.full((chunk,), _INVALID_INDEX, jnp.int32),
    )
    xs = (ref_pixels, ref_active, jnp.arange(ref_pixels.shape[0], dtype=jnp.int32))
    (best, last_d, last_active, last_idx), _ = lax.scan(step, init, xs)
    hi, lo, idx = reduce(best, last_d, last_active, last_idx)
    score = hi.astype(jnp.float32) * jnp.float32(2.0**32) + lo.astype(jnp.float32)
    if rac:
        score = score / jnp.maximum(q_active, 1).astype(jnp.float32)
    return idx, score


@functools.partial(jax.jit, static_argnames=("masked", "rac", "top_k"))
def _count_search(queries, q_active, ref_pixels, ref_active, n_refs, *, masked, rac, top_k):
    _TRACE_COUNT["count_search"] += 1  # runs at trace time only: counts compilations
    per_query = functools.partial(
        _query_search,
        ref_pixels=ref_pixels,
        ref_active=ref_active,
        n_refs=n_refs,
        masked=masked,
        rac=rac,
        top_k=top_k,
    )
    return jax.vmap(per_query)(queries, q_active)
