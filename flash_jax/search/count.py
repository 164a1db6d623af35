"""The count baselines' index: SAD, SAD over a pixel subset, and Zoom (:class:`CountIndex`).

For a query count frame ``Q`` and a reference ``R`` (``(H, W)`` counts, see
:func:`flash_jax.frames.count_frames`), over the pixels ``P`` of the prepared
index (all ``H * W`` pixels, or a fixed subset picked by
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
:class:`CountIndex` satisfies the index contract of
:mod:`flash_jax.search.index` with this order (``higher_is_better =
False``): its exact winners (:meth:`CountIndex.ranked`) are ``(s, m, idx)``
with ``s`` the integer key (``D``, or ``D * max(|R|, |Q|)`` with RAC), ``m``
``max(|Q|, 1)`` with RAC (else 1), so the score is ``s / m``; the merges are
those of :mod:`flash_jax.search.ranking`, given this module's comparison.

Exactness: ``D`` is an exact int32 (the public functions check that
``n_pixels * max_count < 2**31``); the Zoom key ``D * max(|R|, |Q|)`` (up to
``2**48``) is formed as an exact 64-bit product of two uint32 limbs and
compared lexicographically, so ranking never goes through a float. The
returned *scores* are float32 (exact for integer distances below ``2**24``).

Memory: the database stays in its compact dtype (uint8 or uint16; counts that
did not fit saturated when the frames were made) and is laid out once in
pixel-major chunks ``(n_chunks, n_pixels, chunk)`` (:meth:`CountIndex.build`);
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
from dataclasses import dataclass, field
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..frames import check_count_frames
from . import ranking
from .checks import check_chunk, check_flag, check_positive, check_top_k, next_pow2

__all__ = ["CountIndex"]

_U32_MAX = 0xFFFFFFFF
_WORST = (_U32_MAX, _U32_MAX, ranking.INVALID_INDEX)  # "no candidate": after every key
_INT32_LIMIT = 1 << 31
_TRACE_COUNT = {"search": 0}


def before(a, b):
    """True where candidate ``a = (hi, lo, idx)`` ranks before ``b``: the smaller key
    ``hi * 2**32 + lo``, then the lower index (the comparison given to the merges)."""
    return (a[0] < b[0]) | ((a[0] == b[0]) & ((a[1] < b[1]) | ((a[1] == b[1]) & (a[2] < b[2]))))


@dataclass(frozen=True)
class CountIndex:
    """A count database laid out for SAD / Zoom search (device arrays); lower is better.

    Satisfies :class:`flash_jax.search.Index` (module docstring). Build one
    with :meth:`build`.

    Attributes:
      counts: uint8/uint16 ``(n_chunks, n_pixels, chunk)``: the counts of the
        selected pixels, pixel-major chunks, zero-padded (clipped at ``clip``).
      active: int32 ``(n_chunks, chunk)``: ``|R|``, active pixels of the whole
        reference frame (before any pixel selection or clipping).
      n_refs: number of real references (the rest of the last chunk is padding).
      frame_shape: ``(H, W)`` of the frames the index was built from.
      pixel_index: int64 ``(n_pixels,)`` flat (row-major) indices of the
        selected pixels, or None for all pixels.
      clip: counts were clipped at this value (queries are clipped alike), or None.
      max_count: largest stored count (for the int32 overflow check).
      masked: sum over the query's active pixels only (Zoom's ``D``), else
        over all selected pixels (SAD).
      query_batch: queries per compiled call of :meth:`search`.
      pixels: the pixel selection the index was built with, as its maker
        describes it (e.g. a :class:`~flash_jax.pixel_selection.PixelSelection`),
        or None; not used by the search.
      built_by: the name of the method that built it (its maker's check), or None.
    """

    higher_is_better: ClassVar[bool] = False

    counts: jax.Array
    active: jax.Array
    n_refs: int
    frame_shape: tuple[int, int]
    pixel_index: np.ndarray | None
    clip: int | None
    max_count: int
    masked: bool = False
    query_batch: int = 64
    pixels: object = field(default=None, compare=False)
    built_by: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "masked", check_flag("masked", self.masked))
        object.__setattr__(self, "query_batch", check_positive("query_batch", self.query_batch))

    @classmethod
    def build(
        cls,
        refs,
        *,
        pixel_index=None,
        clip: int | None = None,
        ref_chunk: int = 1024,
        masked: bool = False,
        query_batch: int = 64,
        pixels=None,
        built_by: str | None = None,
    ) -> CountIndex:
        """Lay uint8/uint16 ``(n_ref, H, W)`` reference count frames out for search (once).

        Works chunk by chunk in the frames' own dtype: the database is never
        widened as a whole (peak memory: the input plus its laid-out copy,
        about ``n_ref * n_pixels`` bytes each at uint8).

        Args:
          refs: uint8/uint16 ``(n_ref, H, W)`` reference count frames.
          pixel_index: optional int ``(n_pixels,)`` flat row-major indices
            ``y * W + x`` of the pixels to compare (default: all ``H * W``).
          clip: clip counts at this value (None: no clipping).
          ref_chunk: references per scan step, a power of two (memory per
            step is ``query_batch * ref_chunk * 4`` bytes of int32 distances).
          masked, query_batch, pixels, built_by: as the attributes.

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
        return cls(
            counts=jnp.asarray(layout),
            active=jnp.asarray(active),
            n_refs=int(n_refs),
            frame_shape=(int(h), int(w)),
            pixel_index=pixel_index,
            clip=clip,
            max_count=max_count,
            masked=masked,
            query_batch=query_batch,
            pixels=pixels,
            built_by=built_by,
        )

    @property
    def n_words(self) -> int:
        """Values per query frame: ``H * W`` pixel counts."""
        return int(self.frame_shape[0] * self.frame_shape[1])

    @property
    def frame_size(self) -> tuple[int, int]:
        """``(width, height)`` of the frames."""
        return int(self.frame_shape[1]), int(self.frame_shape[0])

    @property
    def n_pixels(self) -> int:
        """Pixels compared per frame."""
        return int(self.counts.shape[1])

    @property
    def chunk(self) -> int:
        """References per scan step."""
        return int(self.counts.shape[2])

    def search(
        self, queries, *, k: int | None = None, rac: bool = True
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference(s) of every query by SAD or Zoom (lower is better).

        Args:
          queries: uint8/uint16 ``(n_query, H, W)`` query count frames, the
            same ``(H, W)`` as the index.
          k: None for the single best match; an int for the ``k`` best in
            rank order.
          rac: rank by ``D * max(|R|, |Q|) / |Q|`` (Zoom's weight ``w'``);
            Zoom with ``masked``, but defined for either.

        Returns:
          ``(indices, scores)``: int32 and float32, shape ``(n_query,)`` (or
          ``(n_query, k)``), best first. Scores are the distances ``D`` (or
          ``D * w'`` with ``rac``), lower is better.

        Raises:
          TypeError: wrong dtype, ``rac`` not a bool. ValueError: frame shape
          differs from the index's, bad ``k``, overflow risk.
        """
        n_query, kk, results = self._run(queries, k, rac)
        out_shape = (n_query,) if k is None else (n_query, kk)
        if n_query == 0:
            return jnp.zeros(out_shape, jnp.int32), jnp.zeros(out_shape, jnp.float32)
        idx = jnp.concatenate([r[2] for r in results])
        score = jnp.concatenate([r[3] for r in results])
        return idx.reshape(out_shape), score.reshape(out_shape)

    def ranked(self, queries, *, k: int, rac: bool):
        """Exact winners ``(s, m, idx)``, int64 numpy ``(n_query, k)`` each, lower ``s / m``
        first (module docstring); checks as :meth:`search`."""
        n_query, kk, results = self._run(queries, k, rac)
        out = tuple(np.zeros((n_query, kk), np.int64) for _ in range(3))
        if n_query == 0:
            return out
        hi = np.concatenate([np.asarray(r[0]) for r in results]).astype(np.int64)
        lo = np.concatenate([np.asarray(r[1]) for r in results]).astype(np.int64)
        idx = np.concatenate([np.asarray(r[2]) for r in results]).astype(np.int64)
        s = (hi << 32) | lo
        if rac:
            q = check_count_frames("query frames", queries)
            q_active = np.count_nonzero(q.reshape(n_query, -1), axis=1)
            m = np.broadcast_to(np.maximum(q_active, 1).reshape(-1, 1), (n_query, kk))
        else:
            m = np.ones((n_query, kk), np.int64)
        return s.reshape(n_query, kk), np.array(m, np.int64), idx.reshape(n_query, kk)

    def _run(self, queries, k, rac):
        """Checked queries searched in batches: ``(n_query, k, [(hi, lo, idx, score), ...])``."""
        rac = check_flag("rac", rac)
        queries = check_count_frames("query frames", queries)
        qh, qw = queries.shape[1:]
        h, w = self.frame_shape
        if (qh, qw) != (h, w):
            raise ValueError(
                f"query frames are {qw}x{qh} (WxH) but the index was built for {w}x{h} frames"
            )
        kk = check_top_k(k, self.n_refs)
        n_query = queries.shape[0]
        if n_query == 0:
            return 0, kk, []
        q_pixels, q_active = _select_queries(queries, self)
        _check_range(self.n_pixels, max(self.max_count, int(q_pixels.max())))
        batch = int(min(self.query_batch, n_query))
        n_refs = jnp.int32(self.n_refs)
        results = []
        for start in range(0, n_query, batch):
            block = q_pixels[start : start + batch]
            act = q_active[start : start + batch]
            valid = block.shape[0]
            if valid < batch:
                block = np.concatenate([block, np.zeros((batch - valid, block.shape[1]), np.int32)])
                act = np.concatenate([act, np.zeros(batch - valid, np.int32)])
            out = _count_search(
                jnp.asarray(block),
                jnp.asarray(act),
                self.counts,
                self.active,
                n_refs,
                masked=self.masked,
                rac=rac,
                top_k=kk,
            )
            results.append(tuple(x[:valid].reshape(valid, -1) for x in out))
        return n_query, kk, results


def _check_clip(clip):
    if clip is None:
        return None
    return min(check_positive("clip", clip), 65535)


def _check_range(n_pixels: int, max_count: int) -> None:
    if n_pixels * max_count >= _INT32_LIMIT:
        raise ValueError(
            f"distances over {n_pixels} pixels with counts up to {max_count} could overflow "
            "int32; clip the counts (clip=...) or use fewer pixels"
        )


def _check_range(n_pixels: int, max_count: int) -> None:
    if n_pixels * max_count >= _INT32_LIMIT:
        raise ValueError(
            f"distances over {n_pixels} pixels with counts up to {max_count} could overflow "
            "int32; clip the counts (clip=...) or use fewer pixels"
        )


def _select_queries(queries: np.ndarray, index: CountIndex):
    """Query pixels as int32 ``(n, n_pixels)`` and ``|Q|`` int32 ``(n,)`` (full frame)."""
    n = queries.shape[0]
    flat = queries.reshape(n, -1)
    q_active = np.count_nonzero(flat, axis=1).astype(np.int32)
    sel = flat if index.pixel_index is None else flat[:, index.pixel_index]
    if index.clip is not None:
        sel = np.minimum(sel, np.asarray(index.clip, dtype=sel.dtype))
    return sel.astype(np.int32), q_active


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


# --------------------------------------------------------------------------- the kernel


_PIXEL_BLOCK = 64  # pixels per unrolled block (jnp.sum over the pixel axis is far slower)


def _query_distances(q, chunk_pixels, *, masked: bool):
    """``D`` of one query ``q`` int32 ``(n_pixels,)`` against a chunk ``(n_pixels, chunk)``.

    A ``fori_loop`` over blocks of 64 pixels, each an unrolled chain of
    elementwise adds over pixel-major rows (vectorised across references);
    ``jnp.sum`` over the pixel axis compiles to a much slower loop on CPU
    (``experiments/results/search_notes.md``).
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
    """Running top-k of one query over all chunks: ``(hi, lo, idx, score)``, each ``()`` or
    ``(top_k,)``: the key ``hi * 2**32 + lo``, the reference and its float32 score."""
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
            jnp.where(valid, idx, jnp.int32(ranking.INVALID_INDEX)),
        )
        if top_k == 1:
            return ranking.keep_better(best, ranking.tree_best(cand, before=before), before=before)
        return ranking.merge_top_k(best, cand, k=top_k, before=before, worst=_WORST)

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
        jnp.full(shape, ranking.INVALID_INDEX, jnp.int32),
    )
    # chunk "-1": all invalid (index past n_refs), so the first reduction is a no-op.
    init = (
        best0,
        jnp.zeros((chunk,), jnp.int32),
        jnp.zeros((chunk,), jnp.int32),
        jnp.full((chunk,), ranking.INVALID_INDEX, jnp.int32),
    )
    xs = (ref_pixels, ref_active, jnp.arange(ref_pixels.shape[0], dtype=jnp.int32))
    (best, last_d, last_active, last_idx), _ = lax.scan(step, init, xs)
    hi, lo, idx = reduce(best, last_d, last_active, last_idx)
    score = hi.astype(jnp.float32) * jnp.float32(2.0**32) + lo.astype(jnp.float32)
    if rac:
        score = score / jnp.maximum(q_active, 1).astype(jnp.float32)
    return hi, lo, idx, score


@functools.partial(jax.jit, static_argnames=("masked", "rac", "top_k"))
def _count_search(queries, q_active, ref_pixels, ref_active, n_refs, *, masked, rac, top_k):
    _TRACE_COUNT["search"] += 1  # runs at trace time only: counts compilations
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


def compile_count() -> int:
    """How many times the count kernel has been traced (compiled) so far."""
    return int(_TRACE_COUNT["search"])
