"""Which layout answers a query batch faster: a cost model measured on the machine at hand.

Both layouts cost time linear in the database size ``N`` and return
identical results, so the choice is only about speed and is made per
reference. The model has the shape of the two algorithms:

* dense (:mod:`flash_jax.search.dense`), a batch of ``B`` queries:
  ``B * dense_query`` for ``B < 8`` (one pass over the database per query),
  ``dense_batch + B * dense_batch_query`` from 8 on (queries in lanes: one
  pass per batch);
* transposed (:mod:`flash_jax.search.transposed`), per query, with ``rows``
  = the query's active pixels padded to its bucket (15, 30, 45, 60, 90, 120,
  180, 240, 480, 960, ...): ``transposed_query + rows * transposed_row`` up
  to 240 rows (byte counters), ``transposed_wide_query + rows *
  transposed_wide_row`` above (int32 counters).

The coefficients (seconds per reference) are not constants of the library:
:meth:`CostModel.calibrate` measures them by timing the kernels themselves,
on the indexes to choose between (a :class:`~flash_jax.search.HybridIndex`
calibrates on its own two layouts at its first ``layout="auto"`` search, so
the per-call overheads at its size are included) or on a synthetic database;
:func:`measured_model` caches one synthetic-database model per (backend,
words per frame). The transposed index is chosen when its summed cost is lower
(ties go to the dense kernel). ``experiments/transposed_vs_dense.py`` checks
the choice against the measured winner (committed under
``experiments/results/transposed/``).
"""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass

import jax
import numpy as np

from .checks import check_positive
from .dense import LANES_FROM, DenseIndex, prepare_refs
from .transposed import TransposedIndex, build_transposed_index, recount
from .transposed_programs import BYTE_ROWS, SEGMENT, bucket

__all__ = ["CostModel", "measured_model", "prefer_transposed"]

CALIBRATION_REFS = 1 << 16  # references of the calibration database
CALIBRATION_ACTIVE = 27  # active pixels per calibration reference (sparse frames)
_ROW_POINTS = (30, 240, 480, 960)  # buckets timed: two per counter regime
_BATCH_POINTS = (16, 64)  # dense batches timed in the queries-in-lanes layout
_TRANSPOSED_QUERIES = 8  # queries per transposed timing (pipelined, as in a batch)


@dataclass(frozen=True)
class CostModel:
    """Per-reference costs (seconds) of the two layouts; see the module docstring.

    Attributes:
      dense_query: dense, per query, batches of fewer than 8.
      dense_batch: dense, per batch of 8 or more (queries in lanes).
      dense_batch_query: dense, per query in such a batch.
      transposed_query: transposed, per query, buckets up to 240 rows.
      transposed_row: transposed, per query and bucket row, up to 240 rows.
      transposed_wide_query: as ``transposed_query``, above 240 rows.
      transposed_wide_row: as ``transposed_row``, above 240 rows.
      host_recount: seconds per active pixel and candidate segment of 512
        references for the transposed host ranking's recount.
      device_pass: seconds of the transposed device ranking's extra
        programs for one query (taken as one narrow transposed search).
      backend: the JAX backend it was measured on.
    """

    dense_query: float
    dense_batch: float
    dense_batch_query: float
    transposed_query: float
    transposed_row: float
    transposed_wide_query: float
    transposed_wide_row: float
    host_recount: float
    device_pass: float
    backend: str = "cpu"

    def __post_init__(self):
        for name, value in asdict(self).items():
            if name != "backend" and not (isinstance(value, float) and value >= 0):
                raise ValueError(f"CostModel.{name} must be a float >= 0, got {value!r}")
        # (infinite costs are allowed: a layout or path that must never be chosen)

    def dense_cost(self, n_queries: int) -> float:
        """Seconds per reference of the dense kernel for a batch of ``n_queries``."""
        if n_queries < LANES_FROM:
            return self.dense_query * n_queries
        return self.dense_batch + self.dense_batch_query * n_queries

    def transposed_cost(self, rows: int) -> float:
        """Seconds per reference of the transposed index for one query of ``rows`` bucket rows."""
        if rows > BYTE_ROWS:
            return self.transposed_wide_query + self.transposed_wide_row * rows
        return self.transposed_query + self.transposed_row * rows

    def prefer_transposed(self, n_queries: int, active_pixels) -> bool:
        """Whether the transposed index is expected to be faster (see :func:`prefer_transposed`)."""
        ks = _active_pixels(n_queries, active_pixels)
        cost = sum(self.transposed_cost(bucket(int(k))) for k in ks)
        return bool(cost < self.dense_cost(len(ks)))

    def host_affordable(self, k: int, n_cand: int, rows: int, n_segments: int) -> bool:
        """Whether recounting ``n_cand`` candidate segments on the host beats the device passes.

        Host: ``k * n_cand`` pixel-segments recounted. Device: a count
        program over the block (``n_segments * 512`` references at the
        transposed per-row cost of ``rows`` rows) plus its ranking programs.
        """
        device = SEGMENT * n_segments * self.transposed_cost(rows) + self.device_pass
        return self.host_recount * k * n_cand <= device

    @classmethod
    def calibrate(
        cls,
        *,
        dense: DenseIndex | None = None,
        transposed: TransposedIndex | None = None,
        n_words: int = 175,
        n_refs: int = CALIBRATION_REFS,
    ) -> CostModel:
        """Measure the coefficients on the machine at hand by timing the kernels.

        Times :meth:`DenseIndex.search` (batches of 1, 16 and 64) and
        :meth:`TransposedIndex.search` (8 queries with the fewest active
        pixels of the buckets of 30, 240, 480 and 960 rows); each figure is
        the fastest of 3 timed calls after a warm-up (compile) call (other
        processes only ever slow a call down).

        Args:
          dense, transposed: the indexes to time (both or neither), e.g. a
            :class:`HybridIndex`'s: the costs then include the per-call
            overheads at that database size, so the choice is right for it.
          n_words, n_refs: without indexes, a synthetic database of
            ``n_refs`` references of ``n_words`` words (27 active pixels each)
            is built and timed.

        Returns:
          A :class:`CostModel` (seconds per reference of the timed database).
        """
        rng = np.random.default_rng(0)
        if (dense is None) != (transposed is None):
            raise ValueError("give both indexes (dense and transposed) or neither")
        if dense is None:
            n_words = check_positive("n_words", n_words)
            n_refs = check_positive("n_refs", n_refs)
            refs = _sparse_frames(rng, n_refs, min(CALIBRATION_ACTIVE, 32 * n_words), n_words)
            dense, transposed = prepare_refs(refs), build_transposed_index(refs)
            del refs
        n_words, n_pixels = dense.n_words, transposed.n_pixels
        per_ref = 1.0 / dense.n_refs

        def frames(n, active):
            return _sparse_frames(rng, n, min(active, n_pixels), n_words, n_pixels=n_pixels)

        def dense_time(b):
            q = frames(b, CALIBRATION_ACTIVE)
            return _fastest(lambda: dense.search(q)) * per_ref

        d1 = dense_time(1)
        (b1, t1), (b2, t2) = ((b, dense_time(b)) for b in _BATCH_POINTS)
        slope = max((t2 - t1) / (b2 - b1), 0.0)

        def trans_time(rows, model):
            # the fewest active pixels of the bucket (more only add ties to rank)
            q = frames(_TRANSPOSED_QUERIES, _smallest_in_bucket(rows))
            run = lambda: transposed.search(q, cost_model=model)  # noqa: E731
            return _fastest(run) * per_ref / _TRANSPOSED_QUERIES

        host_recount = _recount_time(rng)
        p = _ROW_POINTS
        # timed with the host ranking throughout (an infinite device cost says so): the
        # calibration queries have few candidate segments, and nothing here needs a model
        host_only = cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, host_recount, float("inf"))
        times = {rows: trans_time(rows, host_only) for rows in p}
        narrow = _line(p[0], times[p[0]], p[1], times[p[1]])
        wide = _line(p[2], times[p[2]], p[3], times[p[3]])
        return cls(
            dense_query=float(d1),
            dense_batch=float(max(t1 - slope * b1, 0.0)),
            dense_batch_query=float(slope),
            transposed_query=narrow[0],
            transposed_row=narrow[1],
            transposed_wide_query=wide[0],
            transposed_wide_row=wide[1],
            host_recount=host_recount,
            device_pass=float(times[p[0]] * dense.n_refs),
            backend=jax.default_backend(),
        )


@functools.lru_cache(maxsize=8)
def _cached_model(backend: str, n_words: int) -> CostModel:
    return CostModel.calibrate(n_words=n_words)


def measured_model(*, n_words: int = 175) -> CostModel:
    """The :class:`CostModel` of the default backend, calibrated on first use and cached.

    One calibration per (backend, ``n_words``) and process (a few seconds).
    """
    return _cached_model(jax.default_backend(), check_positive("n_words", n_words))


def prefer_transposed(
    n_queries: int, active_pixels, *, model: CostModel | None = None, n_words: int = 175
) -> bool:
    """Whether the transposed index is expected to be faster for this query batch.

    Args:
      n_queries: queries in the batch.
      active_pixels: active pixels per query: an int (every query) or a
        sequence of ``n_queries`` ints.
      model: the :class:`CostModel` to use; None = :func:`measured_model`
        (calibrated on this machine on first use).
      n_words: words per frame, for the default model.

    Returns:
      True when the model's summed transposed cost is below the dense cost
      (ties go to the dense kernel).

    Raises:
      ValueError / TypeError: bad ``n_queries`` or ``active_pixels``.
    """
    _active_pixels(n_queries, active_pixels)  # validate before calibrating
    if model is None:
        model = measured_model(n_words=n_words)
    elif not isinstance(model, CostModel):
        raise TypeError(f"model must be a CostModel or None, got {type(model).__name__}")
    return model.prefer_transposed(n_queries, active_pixels)


def _active_pixels(n_queries, active_pixels) -> np.ndarray:
    n_queries = check_positive("n_queries", n_queries)
    ks = np.asarray(active_pixels)
    if ks.dtype == bool or not np.issubdtype(ks.dtype, np.integer):
        raise TypeError(f"active_pixels must be integers, got dtype {ks.dtype}")
    if ks.ndim == 0:
        ks = np.full(n_queries, ks)
    elif ks.shape != (n_queries,):
        raise ValueError(
            f"active_pixels must be one int or {n_queries} ints (one per query), "
            f"got shape {ks.shape}"
        )
    if np.any(ks < 0):
        raise ValueError("active_pixels must be >= 0")
    return ks


def _smallest_in_bucket(rows: int) -> int:
    """The fewest active pixels whose bucket is ``rows``."""
    k = rows
    while k > 1 and bucket(k - 1) == rows:
        k -= 1
    return k


def _line(x1, y1, x2, y2) -> tuple[float, float]:
    """``(intercept, slope)`` through two points, both clipped at 0."""
    slope = max((y2 - y1) / (x2 - x1), 0.0)
    return float(max(y1 - slope * x1, 0.0)), float(slope)


def _sparse_frames(rng, n: int, active: int, n_words: int, *, n_pixels=None) -> np.ndarray:
    """``n`` packed frames of ``n_words`` words with ``active`` of ``n_pixels`` pixels each."""
    n_pixels = 32 * n_words if n_pixels is None else n_pixels
    out = np.zeros((n, n_words), np.uint32)
    pix = np.argsort(rng.random((n, n_pixels)), axis=1)[:, :active] if n <= 64 else None
    if pix is None:  # many frames: sampling with rare repeats is close enough for timing
        pix = rng.integers(0, n_pixels, (n, active))
    rows = np.repeat(np.arange(n), active)
    flat = pix.reshape(-1)
    np.bitwise_or.at(out, (rows, flat // 32), np.uint32(1) << (flat % 32).astype(np.uint32))
    return out


def _fastest(fn, repeats: int = 3) -> float:
    """Seconds of the fastest of ``repeats`` calls after a warm-up (compile) call."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(min(times))


def _recount_time(rng, k: int = 30, n_cand: int = 16, n_segments: int = 64) -> float:
    """Seconds per (active pixel, segment) of the host recount (numpy, no compilation)."""
    rows = rng.integers(0, 1 << 32, (k + 1, n_segments, 16), dtype=np.uint32)
    pixels = np.arange(k)
    segs = np.sort(rng.choice(n_segments, n_cand, replace=False))
    return _fastest(lambda: recount(rows, pixels, segs), repeats=5) / (k * n_cand)
