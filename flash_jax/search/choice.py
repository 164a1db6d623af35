"""Which layout answers a query batch faster: a cost model measured on the machine at hand.

Both layouts cost time linear in the database size ``N`` and return
identical results, so the choice is only about speed and is made per
reference. The model has the shape of the two algorithms (seconds per
reference; ``B`` queries, ``rows`` = a query's active pixels padded to its
bucket: 15, 30, 45, 60, 90, 120, 180, 240, 480, 960, ...):

* dense (:mod:`flash_jax.search.dense`): ``B * dense_query`` for ``B < 8``
  (one pass over the database per query), ``dense_batch + B *
  dense_batch_query`` from 8 on (queries in lanes: one pass per batch);
* transposed (:mod:`flash_jax.search.transposed`), per query:
  ``transposed_query + rows * transposed_row`` up to 240 rows (byte
  counters), ``transposed_wide_query + rows * transposed_wide_row`` above
  (the rows are counted in a loop over blocks of 240).

The coefficients are not constants of the library. :func:`measure_rates`
times three small fixed-shape XLA programs on synthetic data, each the
inner loop of a kernel (compiled once per process and backend, concurrently;
its cost: ``experiments/results/search_notes.md``):

* *stream*: one query against 65,536 references of 32 words, 16 references
  per vector (the dense kernel's per-query pass), at the top level of a
  program: seconds per reference word;
* *loop*: the same pass inside a loop over blocks of references (XLA:CPU
  splits a top-level loop over the cores, not a loop body): seconds per
  reference word;
* *lanes*: 4 blocks of 16 queries in vector lanes against 64 chunks of 512
  references of 32 words (the batched dense kernel's scan): seconds per
  reference word and block of 16 queries.

A bytes model extrapolates them to a database of ``n_words`` words per frame
(:meth:`Rates.model`). The dense kernel reads ``4 n_words`` bytes per
reference and query (``dense_query = n_words * stream``), a batch reads them
once (``dense_batch = dense_query``) and adds ``n_words`` lane steps per
reference and block of 16 queries (``dense_batch_query = n_words * lanes /
16``). The transposed index reads one bit per reference and row
(``transposed_row = stream / 32``; ``transposed_wide_row = loop / 32``, as its
wide path loops) plus ~3 bytes per reference for its filter
(``transposed_query = transposed_wide_query = 3/4 stream``). Per-call
overheads (microseconds, not per reference) are left out: they matter only
for databases small enough that both layouts answer within a millisecond.
:func:`measured_model` caches the rates per backend. The transposed index is
chosen when its summed cost is lower (ties go to the dense kernel); how
often it picks the measured winner: ``experiments/results/search_notes.md``.
"""

from __future__ import annotations

import functools
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .checks import check_positive
from .compiled import Compiled, default_on_cpu
from .dense import LANES, LANES_FROM
from .transposed_programs import BYTE_ROWS, SEGMENT, bucket, recount

__all__ = ["CostModel", "Rates", "measure_rates", "measured_model", "prefer_transposed"]

STREAM_WORDS = 32  #: words per reference of the stream and loop programs
STREAM_REFS = 1 << 16  #: references of the stream program (8 MiB: past the per-core caches)
LOOP_BLOCKS = 4  #: blocks of STREAM_REFS / 4 references the loop program runs over at most
LANE_WORDS = 32  #: words per reference of the lanes program
LANE_CHUNKS = 64  #: chunks of 512 references the lanes program scans
LANE_BLOCKS = 4  #: blocks of 16 queries of the lanes program
FILTER_BYTES = 3  #: bytes per reference the transposed filter writes and reads
_CHUNK = 512  # references per scan step, as the dense kernel's default chunk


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
        programs for one query (one call of a small compiled program).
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
    def calibrate(cls, *, n_words: int = 175) -> CostModel:
        """A fresh measurement: :func:`measure_rates`, then :meth:`Rates.model` for ``n_words``.

        :func:`measured_model` is the cached form (one measurement per
        backend and process).
        """
        n_words = check_positive("n_words", n_words)
        return measure_rates().model(n_words=n_words)


@dataclass(frozen=True)
class Rates:
    """Seconds per unit of the calibration programs on one backend (module docstring).

    Attributes:
      stream_word: one query, per reference word, references in lanes, at
        the top level of a program.
      loop_word: the same inside a loop.
      lane_word: queries in lanes, per reference word and block of 16 queries.
      program_call: seconds of one call of the loop program over one block
        (2 MiB).
      host_recount: as :attr:`CostModel.host_recount` (numpy, no compilation).
      backend: the JAX backend they were measured on.
    """

    stream_word: float
    loop_word: float
    lane_word: float
    program_call: float
    host_recount: float
    backend: str

    def model(self, *, n_words: int) -> CostModel:
        """The :class:`CostModel` of a database of ``n_words`` words per frame (bytes model)."""
        n_words = check_positive("n_words", n_words)
        transposed_query = FILTER_BYTES / 4 * self.stream_word
        return CostModel(
            dense_query=n_words * self.stream_word,
            dense_batch=n_words * self.stream_word,
            dense_batch_query=n_words * self.lane_word / LANES,
            transposed_query=transposed_query,
            transposed_row=self.stream_word / 32,
            transposed_wide_query=transposed_query,
            transposed_wide_row=self.loop_word / 32,
            host_recount=self.host_recount,
            device_pass=self.program_call,
            backend=self.backend,
        )


# --------------------------------------------------------------------------- calibration programs


def _stream_pass(q, rows):
    """``popcount(q AND r)`` summed over the words, 16 references per vector: ``(n / 16, 16)``."""
    acc = lax.population_count(q[0] & rows[:, 0, :])
    for w in range(1, rows.shape[1]):
        acc = acc + lax.population_count(q[w] & rows[:, w, :])
    return acc


def _loop_pass(q, blocks, n_blocks):
    """:func:`_stream_pass` over the first ``n_blocks`` blocks, one loop step each."""

    def body(b, acc):
        return acc + _stream_pass(q, lax.dynamic_index_in_dim(blocks, b, 0, keepdims=False))

    return lax.fori_loop(0, n_blocks, body, jnp.zeros(blocks.shape[1:2] + (16,), jnp.uint32))


def _lanes_pass(q_t, chunks):
    """Queries in lanes: each reference word against ``q_t (blocks, words, 16)``, per chunk."""

    def step(best, chunk):
        n_rows, n_words, row = chunk.shape
        refs = chunk.transpose(0, 2, 1).reshape(n_rows * row, n_words)  # reference-major copy
        acc = lax.population_count(refs[:, None, 0, None] & q_t[None, :, 0, :])
        for w in range(1, n_words):
            acc = acc + lax.population_count(refs[:, None, w, None] & q_t[None, :, w, :])
        return jnp.maximum(best, jnp.max(acc, axis=0)), None

    best, _ = lax.scan(step, jnp.zeros((q_t.shape[0], q_t.shape[2]), jnp.uint32), chunks)
    return best


_stream_program = Compiled(_stream_pass)
_loop_program = Compiled(_loop_pass)
_lanes_program = Compiled(_lanes_pass)


def measure_rates() -> Rates:
    """Time the calibration programs on the default backend (module docstring).

    The three programs are compiled concurrently (threads), then each
    figure is the fastest of 7 timed calls after a warm-up call (other
    processes only ever slow a call down). Synthetic data: 8 MiB of random
    words; no compilation outside these programs, nothing of an index.

    Returns:
      The :class:`Rates` of the default backend.
    """
    rng = np.random.default_rng(0)
    cpu = default_on_cpu()
    words = rng.integers(0, 1 << 32, (STREAM_REFS // 16, STREAM_WORDS, 16), dtype=np.uint32)
    rows = jax.device_put(words)
    q = jax.device_put(words[0, :, 0])
    blocks = jax.device_put(words.reshape(LOOP_BLOCKS, -1, STREAM_WORDS, 16))
    lane_refs = words[:, :LANE_WORDS].reshape(-1, _CHUNK // 16, LANE_WORDS, 16)
    chunks = jax.device_put(lane_refs[:LANE_CHUNKS])
    q_lanes = jax.device_put(words[:LANE_BLOCKS, :LANE_WORDS, :])
    jobs = {
        "stream": (_stream_program, (q, rows)),
        "loop": (_loop_program, (q, blocks, np.int32(1))),
        "lanes": (_lanes_program, (q_lanes, chunks)),
    }
    with ThreadPoolExecutor(len(jobs)) as pool:
        futures = {
            name: pool.submit(_compile, program, args, cpu=cpu)
            for name, (program, args) in jobs.items()
        }
        run = {name: f.result() for name, f in futures.items()}
    stream = _fastest(lambda: run["stream"](q, rows)) / (STREAM_REFS * STREAM_WORDS)
    loop = {n: _fastest(lambda: run["loop"](q, blocks, np.int32(n))) for n in (1, LOOP_BLOCKS)}  # noqa: B023
    per_block = STREAM_REFS // LOOP_BLOCKS * STREAM_WORDS
    if loop[LOOP_BLOCKS] > loop[1]:  # the cost of a loop step, without the call's own
        loop_word = (loop[LOOP_BLOCKS] - loop[1]) / ((LOOP_BLOCKS - 1) * per_block)
    else:  # (timing noise) the mean over the steps
        loop_word = loop[LOOP_BLOCKS] / (LOOP_BLOCKS * per_block)
    lanes = _fastest(lambda: run["lanes"](q_lanes, chunks))
    return Rates(
        stream_word=float(stream),
        loop_word=float(loop_word),
        lane_word=float(lanes / (LANE_BLOCKS * LANE_CHUNKS * _CHUNK * LANE_WORDS)),
        program_call=float(loop[1]),
        host_recount=_recount_time(rng),
        backend=jax.default_backend(),
    )


@functools.lru_cache(maxsize=8)
def _cached_rates(backend: str) -> Rates:
    return measure_rates()


#: One measurement at a time: shard threads that need the model at once wait for
#: the first one (two measurements side by side would also time each other).
_RATES_LOCK = threading.Lock()


def measured_model(*, n_words: int = 175) -> CostModel:
    """The :class:`CostModel` of the default backend for ``n_words`` words per frame.

    The rates are measured on first use (:func:`measure_rates`) and cached
    per backend for the process; the model for each
    ``n_words`` is derived from them. Threads that ask at once (the shards of a
    :class:`~flash_jax.search.ShardedIndex`) share one measurement.
    """
    n_words = check_positive("n_words", n_words)
    with _RATES_LOCK:
        return _cached_model(jax.default_backend(), n_words)


@functools.lru_cache(maxsize=32)
def _cached_model(backend: str, n_words: int) -> CostModel:
    # one model per backend and word count: building one (validated) costs ~0.1 ms,
    # which the online path paid twice per search call
    return _cached_rates(backend).model(n_words=n_words)


def prefer_transposed(
    n_queries: int, active_pixels, *, model: CostModel | None = None, n_words: int = 175
) -> bool:
    """Whether the transposed index is expected to be faster for this query batch.

    Args:
      n_queries: queries in the batch.
      active_pixels: active pixels per query: an int (every query) or a
        sequence of ``n_queries`` ints.
      model: the :class:`CostModel` to use; None = :func:`measured_model`
        (measured on this machine on first use).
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


def _compile(program: Compiled, args, *, cpu: bool):
    """``program`` compiled for ``args`` (the jitted form for this backend kind)."""
    return (program.cpu if cpu else program.other).lower(*args).compile()


def _fastest(fn, repeats: int = 7) -> float:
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
