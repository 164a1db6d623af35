"""Throughput study: the Flash kernel vs numpy, FAISS and a dense matmul (a script, not a test).

Every figure is measured in one process, on the same data, after every peer has
been checked to return the expected indices. Run it with

    python experiments/throughput.py            # default grid, < 10 min on 2 cores
    python experiments/throughput.py --quick    # N = 10^4, 10^5; B = 1, 64; ~1 min
    python experiments/throughput.py --full     # adds N = 5.8 x 10^6 (streamed)
    flash-vpr bench --quick                     # the same, through the CLI

and, on a GPU machine (no code change: the backend is JAX's default; numpy and
FAISS stay on the host CPU and skip sizes that would exceed their time budget):

    pip install -U "jax[cuda12]" faiss-cpu psutil
    python experiments/throughput.py --full --batches 1,64,1024,4096 \
        --out experiments/results/throughput_gpu

Grid: N x B x density, except that combinations with ``N B > --heavy`` (5e6)
run at the primary density 170 only (the dense kernels' work does not depend on
the density; this keeps the default run under 10 minutes), and numpy / matmul
combinations estimated (linearly from smaller ones) above ``--budget`` = 60 s,
FAISS above ``--faiss-budget`` = 300 s, are skipped with a note.

Workload (fixed seed; conventions of :mod:`flash_jax.bits`): packed 86x65
binary frames (5,590 pixels, 175 uint32 words = 700 bytes per frame). Each
frame has ``c`` distinct active pixels, ``c`` drawn uniformly from
``[d - d//2, d + d//2]`` (mean ``d``) for the densities ``d`` = 27, 90, 170,
490 (the paper's statistics at 0.125 ms / 1 ms windows, indoor / outdoor).
Queries are independent draws from the same distribution, so low densities
produce many exact ties (a stress test for the tie rule). The database of size
``N`` is the first ``N`` frames of one deterministic sequence, and the batch of
size ``B`` the first ``B`` queries of another. Databases larger than
``--block`` frames (5.8 x 10^6 with ``--full``) are generated and searched in
blocks, never held whole: each method searches each block (median time per
block, summed) and the block winners are merged exactly on the host by
integer cross-multiplication of ``S / max(|R|, |Q|)`` (ties -> lowest index).

What each peer computes (``METHODS``):

* ``flash``: :func:`flash_jax.search.flash_match` with RAC: the index of the
  best Flash score ``S_w = |Q| S / max(|R|, |Q|)``, ``S = popcount(Q AND R)``,
  exact, ties to the lowest index. The database is laid out once
  (:func:`~flash_jax.search.prepare_refs`, reported as ``setup_s``).
* ``numpy``: the same Flash RAC top-1 with ``np.bitwise_and`` +
  ``np.bitwise_count`` + a sum over words, one query at a time over chunks of
  references; exact integer key ``floor(S 2**26 / M)``. Identical indices.
* ``faiss``: ``faiss.IndexBinaryFlat`` ``search(k=1)``: the nearest neighbour
  in **Hamming distance**, a different ranking than Flash, with the same
  popcount work (XOR + popcount over 700 bytes). It is checked by computing
  ``S = (|Q| + |R| - hamming) / 2`` with ``faiss.hammings`` on a query subset:
  ``S`` must equal numpy's overlaps, ``argmax S`` must equal
  ``flash_match(rac=False)`` and the RAC argmax ``flash_match(rac=True)``, and
  the k=1 answer must be at the minimum Hamming distance.
* ``matmul``: dense float32 ``Q @ R.T`` on unpacked 0/1 frames in JAX (``S``
  is exact in float32), then the same exact RAC key and argmax. Run only
  where the unpacked database (22 KB per frame) fits ``--matmul-memory``.

Checks before timing: a numpy reference (overlaps by ``np.bitwise_count``,
exact RAC ranking with :class:`fractions.Fraction` among float64 candidates)
on the first ``--check-queries`` queries; numpy and matmul against Flash on the
whole batch; Flash's first 64 answers at B = 1024 against those at B = 64. Any
disagreement raises :class:`DisagreementError` and no timing is written.

Measures, per (method, N, B, density): median seconds over ``--repeats`` runs
(default 5; 3 when one run takes over ``--slow`` = 2 s, 2 over 10 s; the count
is in the table) after one warm-up call; compile time = warm-up minus median (0 when the
shape was already compiled: ``new_compile``); comparisons/s = ``N B / t``;
database bytes read per second = ``N * 700 B / t`` (one logical pass per
batch); its fraction of the streaming-read bandwidth measured by the script
(best of 3 reads of a ``--bandwidth-bytes`` array, with numpy in one and in all
threads and with a jitted JAX sum); peak RSS (psutil, sampled during the
warm-up call) and its excess over the RSS before the call; whether the database
fits the L3 cache (size read from /sys); the roofline view (700 bytes and
175 x 3 integer ops -- and, popcount, add -- per comparison, so ``0.75 B`` ops
per database byte at batch ``B``); ratios against FAISS and numpy measured in
the same process (``x_faiss = t_faiss / t``: above 1 is faster than FAISS);
the scaling exponent of time with ``N`` (least squares in log-log, 1 = linear).

Output (``--out``, default ``results/throughput/``), written atomically:
``throughput.json`` (keys: ``environment``, ``bandwidth``, ``cache``,
``workload``, ``methods``, ``results``, ``scaling``, ``targets``, ``skipped``,
``notes``), ``throughput.md`` (the same as tables) and ``throughput.png``
(roofline and scaling with N).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .atomic import atomic_path
from .frames import DEFAULT_FRAME_SIZE
from .search import flash_match, prepare_refs

__all__ = [
    "DENSITIES",
    "METHODS",
    "DisagreementError",
    "check_indices",
    "check_faiss",
    "generate_frames",
    "main",
    "merge_best",
    "numpy_match",
    "numpy_overlaps",
    "reference_match",
]

WIDTH, HEIGHT = DEFAULT_FRAME_SIZE
N_PIXELS = WIDTH * HEIGHT  # 5,590
N_WORDS = -(-N_PIXELS // 32)  # 175
FRAME_BYTES = N_WORDS * 4  # 700
OPS_PER_WORD = 3  # and, popcount, add
OPS_PER_COMPARISON = N_WORDS * OPS_PER_WORD  # 525
DENSITIES = {
    27: "0.125 ms indoor",
    90: "0.125 ms outdoor",
    170: "1 ms indoor",
    490: "1 ms outdoor",
}
PRIMARY_DENSITY = 170
METHODS = {
    "flash": "flash_match(rac=True): exact Flash RAC top-1 (ties -> lowest index), JAX",
    "numpy": "np.bitwise_and + np.bitwise_count + sum, exact Flash RAC top-1 (identical indices)",
    "faiss": "faiss.IndexBinaryFlat search k=1: Hamming nearest neighbour (a different "
    "ranking; its Hamming matrix is checked to give Flash's S and indices)",
    "matmul": "dense float32 Q @ R.T on unpacked frames in JAX, exact Flash RAC top-1",
}
GEN_ROWS = 8192  # frames per generator block (the sequence is independent of N)
_KEY_SHIFT = 13  # exact RAC key floor(S * 2**26 / M) needs n_pixels <= 2**13
# vpopcntd estimate for this 2-core CPU, from docs/perf-notes.md (not measured here)
_PERF_NOTES_WORDS_PER_S = 78e9


class DisagreementError(AssertionError):
    """A peer returned other indices than the reference: no timing may be reported."""


# --------------------------------------------------------------------------- workload


def density_range(density: int) -> tuple[int, int]:
    """Inclusive range of active pixels per frame for a mean ``density``."""
    half = density // 2
    return density - half, density + half


def _generator_block(seed: int, stream: int, density: int, block: int):
    """Frames ``[block * GEN_ROWS, (block + 1) * GEN_ROWS)`` of one sequence."""
    rng = np.random.default_rng([seed, stream, density, block])
    lo, hi = density_range(density)
    counts = rng.integers(lo, hi + 1, GEN_ROWS)
    bits = np.zeros((GEN_ROWS, N_WORDS * 32), dtype=bool)
    rows = np.arange(GEN_ROWS)
    need = counts.copy()
    have = np.zeros(GEN_ROWS, dtype=np.int64)
    while True:  # draw with replacement, then top up the rows that drew duplicates
        touched = np.flatnonzero(need)
        if touched.size == 0:
            break
        r = np.repeat(rows[touched], need[touched])
        bits[r, rng.integers(0, N_PIXELS, r.size)] = True
        have[touched] = bits[touched].sum(axis=1)
        need = counts - have
    packed = np.packbits(bits, axis=1, bitorder="little").view("<u4").astype(np.uint32)
    return packed, counts.astype(np.int32)


def generate_frames(n: int, density: int, *, seed: int = 0, stream: int = 0, start: int = 0):
    """Frames ``[start, start + n)`` of a deterministic sequence of sparse packed frames.

    Args:
      n: number of frames.
      density: mean active pixels per frame; each frame has exactly ``c``
        distinct active pixels, ``c`` uniform in :func:`density_range`.
      seed: the workload seed.
      stream: 0 for references, 1 for queries (independent sequences).
      start: first frame (so a database can be generated block by block).

    Returns:
      ``(packed, counts)``: uint32 ``(n, 175)`` (bit order of
      :mod:`flash_jax.bits`) and int32 ``(n,)`` active pixels per frame.
    """
    if n < 0 or start < 0:
        raise ValueError(f"n and start must be >= 0, got n={n}, start={start}")
    if not 1 <= density <= N_PIXELS // 2:
        raise ValueError(f"density must be in [1, {N_PIXELS // 2}], got {density}")
    packed = np.empty((n, N_WORDS), np.uint32)
    counts = np.empty(n, np.int32)
    first, stop = start // GEN_ROWS, -(-(start + n) // GEN_ROWS)
    for block in range(first, stop):
        p, c = _generator_block(seed, stream, density, block)
        lo = max(start, block * GEN_ROWS)
        hi = min(start + n, (block + 1) * GEN_ROWS)
        packed[lo - start : hi - start] = p[lo - block * GEN_ROWS : hi - block * GEN_ROWS]
        counts[lo - start : hi - start] = c[lo - block * GEN_ROWS : hi - block * GEN_ROWS]
    return packed, counts


def popcounts(packed: np.ndarray) -> np.ndarray:
    """Active pixels per packed frame, int64 ``(n,)``."""
    return np.bitwise_count(packed).sum(axis=1, dtype=np.int64)


# --------------------------------------------------------------------------- exact reference


def numpy_overlaps(queries: np.ndarray, refs: np.ndarray, *, chunk: int = 65536) -> np.ndarray:
    """``S[query, ref] = popcount(Q AND R)``, int32 ``(n_query, n_ref)`` (numpy, chunked)."""
    out = np.empty((queries.shape[0], refs.shape[0]), np.int32)
    for i, q in enumerate(queries):
        for lo in range(0, refs.shape[0], chunk):
            part = np.bitwise_count(np.bitwise_and(refs[lo : lo + chunk], q))
            out[i, lo : lo + chunk] = part.sum(axis=1, dtype=np.int32)
    return out


def reference_match(overlaps: np.ndarray, q_pop, r_pop, *, rac: bool) -> np.ndarray:
    """The obviously-correct best reference per query: int64 ``(n_query,)``.

    Without RAC the ranking is that of ``S``; with RAC that of the fraction
    ``S / max(|R|, |Q|, 1)``, compared exactly with :class:`~fractions.Fraction`
    among the float64 candidates (every exact maximiser has the maximal
    correctly-rounded float64 key). Ties go to the lowest index.
    """
    overlaps = np.asarray(overlaps, np.int64)
    r_pop = np.asarray(r_pop, np.int64)
    best = np.empty(overlaps.shape[0], np.int64)
    for i, s in enumerate(overlaps):
        if not rac:
            best[i] = int(np.argmax(s))  # first maximum = lowest index
            continue
        m = np.maximum(np.maximum(r_pop, int(q_pop[i])), 1)
        key = s / m
        k_max = key.max()
        if k_max == 0:
            best[i] = 0
            continue
        cand = np.flatnonzero(key >= k_max * (1 - 1e-9))
        values = [Fraction(int(s[c]), int(m[c])) for c in cand]
        best[i] = int(cand[values.index(max(values))])  # index(): the first = lowest
    return best


def _rac_key(s: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``floor(S * 2**26 / M)``: ranks ``S / M`` exactly for ``S <= M <= 2**13`` (int64)."""
    # distinct fractions S/M <= 1 with M <= 2**13 differ by >= 1 / (M1 M2) >= 2**-26
    return (s.astype(np.int64) << (2 * _KEY_SHIFT)) // m


def numpy_match(queries: np.ndarray, refs: np.ndarray, r_pop=None, *, chunk: int = 65536):
    """The numpy peer: Flash RAC top-1 per query, int64 ``(n_query,)`` (ties -> lowest)."""
    r_pop = popcounts(refs) if r_pop is None else r_pop
    q_pop = popcounts(queries)
    out = np.empty(queries.shape[0], np.int64)
    s = np.empty(refs.shape[0], np.int64)
    for i, q in enumerate(queries):
        for lo in range(0, refs.shape[0], chunk):
            part = np.bitwise_count(np.bitwise_and(refs[lo : lo + chunk], q))
            s[lo : lo + chunk] = part.sum(axis=1, dtype=np.int64)
        m = np.maximum(np.maximum(r_pop, q_pop[i]), 1)
        out[i] = int(np.argmax(_rac_key(s, m)))
    return out


def check_indices(method: str, got, expected, *, what: str = "") -> None:
    """Raise :class:`DisagreementError` unless ``got`` equals ``expected`` exactly.

    Args:
      method: the peer's name (for the message).
      got: its indices ``(n_query,)``.
      expected: the reference indices, same shape.
      what: the workload (for the message).
    """
    got = np.asarray(got).astype(np.int64).ravel()
    expected = np.asarray(expected).astype(np.int64).ravel()
    if got.shape != expected.shape:
        raise DisagreementError(
            f"{method} {what}: {got.shape[0]} indices, the reference has {expected.shape[0]}"
        )
    bad = np.flatnonzero(got != expected)
    if bad.size:
        q = int(bad[0])
        raise DisagreementError(
            f"{method} {what}: {bad.size} of {got.size} queries disagree with the reference; "
            f"first: query {q} -> {int(got[q])}, expected {int(expected[q])}"
        )


def faiss_hammings(queries: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """Hamming distances ``(n_query, n_ref)`` int32 from ``faiss.hammings``."""
    import faiss

    q = np.ascontiguousarray(queries).view(np.uint8)
    r = np.ascontiguousarray(refs).view(np.uint8)
    dis = np.empty((q.shape[0], r.shape[0]), np.int32)
    faiss.hammings(
        faiss.swig_ptr(q), faiss.swig_ptr(r), q.shape[0], r.shape[0], q.shape[1],
        faiss.swig_ptr(dis),
    )  # fmt: skip
    return dis


def check_faiss(
    hamming, overlaps, q_pop, r_pop, *, flash_plain, flash_rac, knn_distances, what: str = ""
) -> None:
    """Check that FAISS's Hamming distances give exactly Flash's overlaps and indices.

    Args:
      hamming: FAISS Hamming matrix ``(n_query, n_ref)`` of a query subset.
      overlaps: numpy ``S`` of the same subset.
      q_pop, r_pop: popcounts of the queries and the references.
      flash_plain: ``flash_match(rac=False)`` indices of the subset.
      flash_rac: ``flash_match(rac=True)`` indices of the subset.
      knn_distances: the distances FAISS ``search(k=1)`` returned for the subset.
      what: the workload (for messages).

    Raises:
      DisagreementError: on any mismatch.
    """
    hamming = np.asarray(hamming, np.int64)
    twice = np.asarray(q_pop, np.int64)[:, None] + np.asarray(r_pop, np.int64)[None, :] - hamming
    if np.any(twice % 2) or not np.array_equal(twice // 2, overlaps):
        raise DisagreementError(f"faiss {what}: (|Q| + |R| - hamming) / 2 != popcount(Q AND R)")
    s = twice // 2
    check_indices("faiss argmax S", reference_match(s, q_pop, r_pop, rac=False), flash_plain,
                  what=what)  # fmt: skip
    check_indices("faiss argmax S_w", reference_match(s, q_pop, r_pop, rac=True), flash_rac,
                  what=what)  # fmt: skip
    knn = np.asarray(knn_distances, np.int64).ravel()
    if not np.array_equal(knn, hamming.min(axis=1)):
        raise DisagreementError(f"faiss {what}: search(k=1) is not at the minimum Hamming distance")


def merge_best(best, block_idx, block_s, block_m, offset: int):
    """Merge a block's winners into the running best ``(idx, s, m)`` exactly.

    ``s / m`` is compared by integer cross-multiplication; on equal scores the
    running best (an earlier block, so a lower index) is kept.
    """
    g_idx = np.asarray(block_idx, np.int64) + offset
    s, m = np.asarray(block_s, np.int64), np.asarray(block_m, np.int64)
    if best is None:
        return g_idx, s, m
    b_idx, b_s, b_m = best
    take = s * b_m > b_s * m
    return np.where(take, g_idx, b_idx), np.where(take, s, b_s), np.where(take, m, b_m)


def winner_scores(queries, refs, idx, *, rac: bool = True):
    """``(S, M)`` of each query against its winner ``refs[idx]`` (M = 1 without RAC)."""
    r = refs[np.asarray(idx, np.int64)]
    s = np.bitwise_count(queries & r).sum(axis=1, dtype=np.int64)
    if not rac:
        return s, np.ones_like(s)
    m = np.maximum(np.maximum(popcounts(r), popcounts(queries)), 1)
    return s, m


# --------------------------------------------------------------------------- peers


def _dense_match_impl(q_packed, r_dense, r_pop):
    shifts = jnp.arange(32, dtype=jnp.uint32)
    bits = (q_packed[:, :, None] >> shifts) & jnp.uint32(1)
    q_dense = bits.reshape(q_packed.shape[0], -1)[:, :N_PIXELS].astype(jnp.float32)
    s = (q_dense @ r_dense.T).astype(jnp.int32)  # exact: 0/1 inputs, sums <= 5,590
    q_pop = jnp.sum(bits, axis=(1, 2), dtype=jnp.int32)
    m = jnp.maximum(jnp.maximum(r_pop[None, :], q_pop[:, None]), 1)
    # floor(S * 2**26 / M) by long division in base 2**13 (int32 only)
    shift = jnp.int32(_KEY_SHIFT)
    high = (s << shift) // m
    rest = (s << shift) - high * m
    key = (high << shift) + (rest << shift) // m
    return jnp.argmax(key, axis=1)


_dense_match = jax.jit(_dense_match_impl)


@dataclass
class Peer:
    """A method under test: ``setup(refs) -> state`` once per block, ``run(state, q)``."""

    name: str
    setup: Callable
    run: Callable  # returns indices (np.ndarray) or (indices, distances) for faiss


def _flash_setup(refs, options):
    prepared = prepare_refs(jnp.asarray(refs), ref_chunk=options["ref_chunk"])
    jax.block_until_ready(prepared.blocks)
    return prepared


def _flash_run(prepared, queries, options):
    idx, _ = flash_match(queries, prepared, rac=True, query_batch=options["query_batch"])
    return np.asarray(idx)


def _numpy_setup(refs, options):
    return refs, popcounts(refs)


def _numpy_run(state, queries, options):
    refs, r_pop = state
    return numpy_match(queries, refs, r_pop)


def _faiss_setup(refs, options):
    import faiss

    index = faiss.IndexBinaryFlat(N_WORDS * 32)
    index.add(np.ascontiguousarray(refs).view(np.uint8))
    return index


def _faiss_run(index, queries, options):
    dist, idx = index.search(np.ascontiguousarray(queries).view(np.uint8), 1)
    return idx[:, 0].astype(np.int64), dist[:, 0].astype(np.int64)


def _matmul_setup(refs, options):
    bits = np.unpackbits(refs.view(np.uint8), axis=1, bitorder="little")[:, :N_PIXELS]
    dense = jnp.asarray(bits, dtype=jnp.float32)
    del bits
    r_pop = jnp.asarray(popcounts(refs).astype(np.int32))
    jax.block_until_ready(dense)
    return dense, r_pop


def _matmul_run(state, queries, options):
    dense, r_pop = state
    return np.asarray(_dense_match(jnp.asarray(queries), dense, r_pop)).astype(np.int64)


def make_peers(options) -> dict[str, Peer]:
    def bind(fn):
        return lambda *a: fn(*a, options)

    return {
        "flash": Peer("flash", bind(_flash_setup), bind(_flash_run)),
        "numpy": Peer("numpy", bind(_numpy_setup), bind(_numpy_run)),
        "faiss": Peer("faiss", bind(_faiss_setup), bind(_faiss_run)),
        "matmul": Peer("matmul", bind(_matmul_setup), bind(_matmul_run)),
    }


# --------------------------------------------------------------------------- machine


def _rss() -> int:
    try:
        import psutil

        return int(psutil.Process().memory_info().rss)
    except ImportError:  # resource: the process-lifetime peak only
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


class RssSampler:
    """Peak RSS of this process while the ``with`` block runs (psutil, every 2 ms)."""

    def __enter__(self):
        self.before = _rss()
        self.peak = self.before
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def _loop(self):
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, _rss())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss())


def l3_bytes() -> tuple[int | None, str]:
    """The largest CPU cache in bytes and where it was read (sysfs, else lscpu)."""
    base = Path("/sys/devices/system/cpu/cpu0/cache")
    best, source = None, "unknown"
    for index in sorted(base.glob("index*")):
        try:
            level = int((index / "level").read_text())
            text = (index / "size").read_text().strip().upper()
        except (OSError, ValueError):
            continue
        scale = {"K": 1024, "M": 1024**2, "G": 1024**3}.get(text[-1], 1)
        size = int(text.rstrip("KMG")) * scale
        if level >= 3 and (best is None or size > best):
            best, source = size, f"{index}/size (L{level}: {text})"
    return best, source


def measure_bandwidth(n_bytes: int) -> dict:
    """Streaming-read bandwidth: best of 3 reductions over a ``n_bytes`` uint32 array."""
    a = np.ones(max(1, n_bytes // 4), np.uint32)
    threads = os.cpu_count() or 1
    out = {"array_bytes": int(a.nbytes), "threads": threads}

    def best_of(fn) -> float:
        fn()
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return a.nbytes / min(times)

    def reduce(part):
        return np.add.reduce(part, dtype=np.uint32)  # wraps: only the read matters

    out["numpy_1_thread_B_per_s"] = best_of(lambda: reduce(a))
    parts = np.array_split(a, threads)
    with ThreadPoolExecutor(threads) as pool:
        out["numpy_all_threads_B_per_s"] = best_of(lambda: list(pool.map(reduce, parts)))
    dev = jnp.asarray(a)
    total = jax.jit(lambda x: jnp.sum(x, dtype=jnp.uint32))
    out["jax_sum_B_per_s"] = best_of(lambda: total(dev).block_until_ready())
    on_cpu = jax.default_backend() == "cpu"
    keys = ("numpy_1_thread_B_per_s", "numpy_all_threads_B_per_s", "jax_sum_B_per_s")
    out["streaming_B_per_s"] = max(out[k] for k in keys) if on_cpu else out["jax_sum_B_per_s"]
    out["used_for_fractions"] = (
        "the fastest of the three (the database lives in host memory)"
        if on_cpu
        else "jax_sum (device memory)"
    )
    return out


def environment() -> dict:
    try:
        import faiss

        faiss_info = {"version": faiss.__version__, "threads": faiss.omp_get_max_threads()}
    except ImportError:
        faiss_info = None
    devices = jax.devices()
    device = devices[0]
    info = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "faiss": faiss_info,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in devices],
        "device_kind": getattr(device, "device_kind", device.platform),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    try:
        import psutil

        info["memory_total_bytes"] = int(psutil.virtual_memory().total)
    except ImportError:
        pass
    return info


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _available_memory() -> int:
    if jax.default_backend() != "cpu":
        stats = jax.devices()[0].memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"])
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:
        return 4 << 30


# --------------------------------------------------------------------------- measuring


@dataclass
class Timing:
    first_s: float
    times: list[float]
    output: object = None
    rss_before: int = 0
    rss_peak: int = 0
    new_compile: bool | None = None

    @property
    def median(self) -> float:
        return float(statistics.median(self.times))


def _trace_count() -> int | None:
    from . import search

    counts = getattr(search, "_TRACE_COUNT", None)
    return sum(counts.values()) if isinstance(counts, dict) else None


def measure(fn: Callable, *, repeats: int, slow_s: float, check: Callable | None = None) -> Timing:
    """Warm-up call (RSS sampled, output checked), then ``repeats`` timed calls.

    Calls slower than ``slow_s`` get at most 3 timed runs, slower than
    ``5 slow_s`` at most 2 (the row's ``n_repeats`` says how many).
    """
    traces = _trace_count()
    with RssSampler() as rss:
        t0 = time.perf_counter()
        out = fn()
        first = time.perf_counter() - t0
    after = _trace_count()
    if check is not None:
        check(out)
    times: list[float] = []
    target = repeats
    while len(times) < target:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if times[0] > slow_s:
            target = min(repeats, 3 if times[0] <= 5 * slow_s else 2)
    return Timing(
        first_s=first,
        times=times,
        output=out,
        rss_before=rss.before,
        rss_peak=rss.peak,
        new_compile=None if traces is None else after > traces,
    )


# --------------------------------------------------------------------------- the study


@dataclass
class Config:
    sizes: list[int]
    batches: list[int]
    densities: list[int]
    methods: list[str]
    repeats: int = 5
    slow_s: float = 2.0
    block: int = 1_000_000
    seed: int = 0
    check_queries: int = 8
    budget_s: float = 60.0
    faiss_budget_s: float = 300.0
    heavy: float = 5e6
    matmul_memory: int | None = None
    bandwidth_bytes: int = 2 << 30
    query_batch: int = 256
    ref_chunk: int = 512
    out: Path = Path("results/throughput")
    quiet: bool = False
    skipped: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


class Study:
    """Runs the grid; rows of results in ``self.rows``."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.rows: list[dict] = []
        self.history: dict[tuple[str, int, int], float] = {}
        self.options = {"query_batch": cfg.query_batch, "ref_chunk": cfg.ref_chunk}
        self.peers = make_peers(self.options)
        self.l3, self.l3_source = l3_bytes()
        self.matmul_memory = cfg.matmul_memory or int(0.4 * _available_memory())

    def log(self, text: str) -> None:
        if not self.cfg.quiet:
            print(text, flush=True)

    def skip(self, method, n, b, density, reason) -> None:
        self.cfg.skipped.append(
            {"method": method, "n_ref": n, "batch": b, "density": density, "reason": reason}
        )
        self.log(f"  skip {method:6s} N={n:<8d} B={b:<5d} d={density}: {reason}")

    def estimate(self, method: str, n: int, b: int) -> float | None:
        """Seconds per call, extrapolated linearly from the nearest smaller measurement."""
        same_b = [(n0, t) for (m, n0, b0), t in self.history.items() if m == method and b0 == b]
        same_b = [(n0, t) for n0, t in same_b if n0 <= n]
        if same_b:
            n0, t = max(same_b)
            return t * n / n0
        smaller = [
            (n0 * b0, t)
            for (m, n0, b0), t in self.history.items()
            if m == method and n0 <= n and b0 <= b
        ]
        if smaller:
            w0, t = max(smaller)
            return t * n * b / w0
        return None

    def run(self) -> None:
        cfg = self.cfg
        max_b = max(cfg.batches)
        for density in cfg.densities:
            self.log(f"density {density} ({DENSITIES.get(density, 'custom')})")
            queries, _ = generate_frames(max_b, density, seed=cfg.seed, stream=1)
            in_memory = [n for n in cfg.sizes if n <= cfg.block]
            refs_all = None
            if in_memory:
                t0 = time.perf_counter()
                refs_all, _ = generate_frames(max(in_memory), density, seed=cfg.seed)
                self.log(f"  generated {max(in_memory)} frames in {time.perf_counter() - t0:.1f} s")
            for n in cfg.sizes:
                if n <= cfg.block:
                    blocks = [lambda n=n: refs_all[:n]]
                else:
                    blocks = [
                        lambda lo=lo, n=n: generate_frames(
                            min(cfg.block, n - lo), density, seed=cfg.seed, start=lo
                        )[0]
                        for lo in range(0, n, cfg.block)
                    ]
                self.run_size(n, density, queries, blocks)
            refs_all = None  # free before the next density

    def _plan(self, n: int, density: int, streamed: bool) -> dict[int, list[str]]:
        """Which methods run at each batch size (the rest is recorded as skipped)."""
        cfg = self.cfg
        plan = {}
        for b in cfg.batches:
            if (
                n * b > cfg.heavy
                and density != PRIMARY_DENSITY
                and PRIMARY_DENSITY in (cfg.densities)
            ):
                for m in cfg.methods:
                    self.skip(m, n, b, density, f"N*B > {cfg.heavy:.0e}: primary density only")
                continue
            run = []
            for m in cfg.methods:
                if m == "faiss" and not _has_faiss():
                    self.skip(m, n, b, density, "faiss is not installed")
                    continue
                if m == "matmul":
                    need = min(n, cfg.block) * N_PIXELS * 4
                    if streamed:
                        self.skip(m, n, b, density, "streamed database: dense peer not run")
                        continue
                    if need > self.matmul_memory:
                        self.skip(
                            m, n, b, density,
                            f"unpacked database {need / 2**30:.1f} GiB > "
                            f"{self.matmul_memory / 2**30:.1f} GiB allowed",
                        )  # fmt: skip
                        continue
                budget = {"numpy": cfg.budget_s, "matmul": cfg.budget_s}.get(m)
                if m == "faiss":
                    budget = cfg.faiss_budget_s
                est = self.estimate(m, n, b)
                if budget is not None and est is not None:
                    runs = cfg.repeats if est <= cfg.slow_s else 3 if est <= 5 * cfg.slow_s else 2
                    total = est * (1 + runs)
                    if total > budget:
                        self.skip(m, n, b, density, f"estimated {total:.0f} s > {budget:.0f} s")
                        continue
                run.append(m)
            plan[b] = run
        return plan

    def run_size(self, n: int, density: int, queries: np.ndarray, blocks) -> None:
        cfg = self.cfg
        streamed = len(blocks) > 1
        plan = self._plan(n, density, streamed)
        needed = sorted({m for ms in plan.values() for m in ms} | {"flash"})
        if not any(plan.values()):
            return
        n_check = min(cfg.check_queries, max(plan))
        check_q = queries[:n_check]
        # per (method, batch): summed block medians, and the merged running best
        acc: dict[tuple[str, int], dict] = {}
        ref_best = {True: None, False: None}
        flash_plain_best = None
        offset = 0
        for block_fn in blocks:
            refs = block_fn()
            r_pop = popcounts(refs)
            # ----- the numpy reference on the check subset, this block
            s_check = numpy_overlaps(check_q, refs)
            q_pop_check = popcounts(check_q)
            for rac in (True, False):
                idx = reference_match(s_check, q_pop_check, r_pop, rac=rac)
                s_w, m_w = winner_scores(check_q, refs, idx, rac=rac)
                ref_best[rac] = merge_best(ref_best[rac], idx, s_w, m_w, offset)
            states = {}
            for m in needed:
                t0 = time.perf_counter()
                states[m] = self.peers[m].setup(refs)
                states[m + "_setup_s"] = time.perf_counter() - t0
            # ----- flash without RAC on the check subset (for the FAISS check)
            plain, _ = flash_match(check_q, states["flash"], rac=False)
            plain = np.asarray(plain)
            s_w, m_w = winner_scores(check_q, refs, plain, rac=False)
            flash_plain_best = merge_best(flash_plain_best, plain, s_w, m_w, offset)
            if "faiss" in needed:
                check_faiss(
                    faiss_hammings(check_q, refs), s_check, q_pop_check, r_pop,
                    flash_plain=plain,
                    flash_rac=np.asarray(flash_match(check_q, states["flash"], rac=True)[0]),
                    knn_distances=self.peers["faiss"].run(states["faiss"], check_q)[1],
                    what=f"N={n} d={density} block at {offset}",
                )  # fmt: skip
            for b, methods in plan.items():
                q = queries[:b]
                for m in methods:
                    timing = measure(
                        lambda m=m, q=q: self.peers[m].run(states[m], q),
                        repeats=cfg.repeats,
                        slow_s=cfg.slow_s,
                    )
                    entry = acc.setdefault((m, b), {"median": 0.0, "first": 0.0, "blocks": []})
                    entry["median"] += timing.median
                    entry["first"] += timing.first_s
                    entry["blocks"].append(timing)
                    entry["setup_s"] = entry.get("setup_s", 0.0) + states[m + "_setup_s"]
                    out = timing.output
                    if m == "faiss":
                        idx, dist = out
                        prev = entry.get("best")
                        g = idx + offset
                        if prev is None:
                            entry["best"] = (g, dist)
                        else:
                            take = dist < prev[1]  # ties: the earlier block (lower index)
                            entry["best"] = (np.where(take, g, prev[0]), np.minimum(dist, prev[1]))
                    else:
                        s_w, m_w = winner_scores(q, refs, out)
                        entry["best"] = merge_best(entry.get("best"), out, s_w, m_w, offset)
                    self.log(
                        f"  {m:6s} N={n:<8d} B={b:<5d} d={density:<4d} "
                        f"{timing.median * 1e3:10.2f} ms  (first {timing.first_s * 1e3:.1f} ms)"
                    )
            states = refs = None  # free the block before the next one
            offset += cfg.block
        # ----- checks on the merged answers, then the rows
        what = f"N={n} B={{b}} d={density}"
        check_indices("flash(rac=False)", flash_plain_best[0], ref_best[False][0], what=f"N={n}")
        flash_by_b = {}
        for b, methods in plan.items():
            if "flash" in methods:
                got = acc[("flash", b)]["best"][0]
                check_indices("flash", got[:n_check], ref_best[True][0][: min(b, n_check)],
                              what=what.format(b=b))  # fmt: skip
                flash_by_b[b] = got
        for b in sorted(flash_by_b):
            smaller = [b0 for b0 in flash_by_b if b0 < b]
            if smaller:
                b0 = max(smaller)
                check_indices("flash", flash_by_b[b][:b0], flash_by_b[b0],
                              what=f"{what.format(b=b)} vs B={b0}")  # fmt: skip
        for b, methods in plan.items():
            for m in methods:
                if m in ("numpy", "matmul"):
                    check_indices(m, acc[(m, b)]["best"][0], flash_by_b[b], what=what.format(b=b))
        for b, methods in plan.items():
            for m in methods:
                entry = acc[(m, b)]
                self.history[(m, n, b)] = entry["median"] / len(blocks)
                self.rows.append(self._row(m, n, b, density, entry, streamed, n_check))

    def _row(self, m, n, b, density, entry, streamed, n_check) -> dict:
        cfg = self.cfg
        timings: list[Timing] = entry["blocks"]
        t = entry["median"]
        db_bytes = n * FRAME_BYTES
        compiles = [x.new_compile for x in timings]
        checked = {
            "flash": f"numpy reference on the first {n_check} queries; B-prefix consistency",
            "numpy": "flash on the whole batch",
            "matmul": "flash on the whole batch",
            "faiss": f"hammings -> S == numpy S, argmax == flash on {n_check} queries; "
            "k=1 at min Hamming",
        }[m]
        return {
            "method": m,
            "n_ref": n,
            "batch": b,
            "density": density,
            "density_label": DENSITIES.get(density, "custom"),
            "seconds": t,
            "n_repeats": min(len(x.times) for x in timings),
            "times_s": [x.times for x in timings] if streamed else timings[0].times,
            "first_call_s": entry["first"],
            "compile_s": max(0.0, entry["first"] - t),
            "new_compile": None if None in compiles else any(compiles),
            "setup_s": entry["setup_s"],
            "comparisons_per_s": n * b / t,
            "int_ops_per_s": n * b * OPS_PER_COMPARISON / t,
            "db_bytes": db_bytes,
            "db_bytes_per_s": db_bytes / t,
            "bandwidth_fraction": db_bytes / t / self.bandwidth,
            "bytes_per_comparison": FRAME_BYTES / b,
            "int_ops_per_comparison": OPS_PER_COMPARISON,
            "int_ops_per_db_byte": b * OPS_PER_COMPARISON / FRAME_BYTES,
            "db_fits_l3": None if self.l3 is None else min(n, cfg.block) * FRAME_BYTES <= self.l3,
            "rss_peak_bytes": max(x.rss_peak for x in timings),
            "rss_extra_bytes": max(x.rss_peak - x.rss_before for x in timings),
            "streamed_blocks": len(timings),
            "checked_against": checked,
            "device": str(jax.devices()[0]) if m in ("flash", "matmul") else "host CPU",
        }


def _has_faiss() -> bool:
    try:
        import faiss  # noqa: F401
    except ImportError:
        return False
    return True


# --------------------------------------------------------------------------- summaries


def add_ratios(rows: list[dict]) -> None:
    """``x_faiss`` / ``x_numpy``: the peer's time over this method's time (same workload)."""
    by_key = {(r["method"], r["n_ref"], r["batch"], r["density"]): r for r in rows}
    for r in rows:
        for peer in ("faiss", "numpy"):
            other = by_key.get((peer, r["n_ref"], r["batch"], r["density"]))
            r[f"x_{peer}"] = None if other is None else other["seconds"] / r["seconds"]


def scaling(rows: list[dict]) -> list[dict]:
    """Exponent of time vs N per (method, batch, density), least squares in log-log."""
    groups: dict[tuple, list[tuple[int, float]]] = {}
    for r in rows:
        groups.setdefault((r["method"], r["batch"], r["density"]), []).append(
            (r["n_ref"], r["seconds"])
        )
    out = []
    for (m, b, d), pts in sorted(groups.items()):
        if len(pts) < 2:
            continue
        x = np.log([p[0] for p in pts])
        y = np.log([p[1] for p in pts])
        slope = float(np.polyfit(x, y, 1)[0])
        big = [p for p in pts if p[0] >= 100_000]
        tail = None
        if len(big) >= 2:
            (n0, t0), (n1, t1) = sorted(big)[0], sorted(big)[-1]
            tail = math.log(t1 / t0) / math.log(n1 / n0)
        out.append(
            {
                "method": m,
                "batch": b,
                "density": d,
                "sizes": [p[0] for p in sorted(pts)],
                "exponent": slope,
                "exponent_n_ge_1e5": tail,
            }
        )
    return out


def targets(rows: list[dict], db_read_s: dict[int, float]) -> list[dict]:
    """Issue 7 section 2 targets at N = 10^5 and 10^6 (per density where measured)."""
    by_key = {(r["method"], r["n_ref"], r["batch"], r["density"]): r for r in rows}
    out = []
    for (m, n, b, d), r in sorted(by_key.items()):
        if m != "flash" or n not in (100_000, 1_000_000):
            continue
        faiss_row = by_key.get(("faiss", n, b, d))
        if b == 1024 and faiss_row:
            ratio = faiss_row["seconds"] / r["seconds"]
            out.append(
                {"target": "B=1024: >= 2.5x FAISS throughput", "n_ref": n, "density": d,
                 "value": ratio, "met": ratio >= 2.5}
            )  # fmt: skip
        if b == 1:
            if faiss_row:
                ratio = faiss_row["seconds"] / r["seconds"]
                out.append(
                    {"target": "B=1: no slower than FAISS", "n_ref": n, "density": d,
                     "value": ratio, "met": ratio >= 1.0}
                )  # fmt: skip
            if n in db_read_s:
                ratio = r["seconds"] / db_read_s[n]
                out.append(
                    {"target": "B=1: within 2x of a streaming read of the database",
                     "n_ref": n, "density": d, "value": ratio, "met": ratio <= 2.0}
                )  # fmt: skip
    return out


def measure_db_reads(sizes: Sequence[int], block: int) -> dict[int, float]:
    """Seconds of one streaming read of a database of each size (fastest of numpy/JAX)."""
    out = {}
    threads = os.cpu_count() or 1
    with ThreadPoolExecutor(threads) as pool:
        for n in sizes:
            if n > block:
                continue
            a = np.ones((n, N_WORDS), np.uint32)
            parts = np.array_split(a.reshape(-1), threads)
            dev = jnp.asarray(a)
            total = jax.jit(lambda x: jnp.sum(x, dtype=jnp.uint32))
            fns = [lambda: total(dev).block_until_ready()]
            if jax.default_backend() == "cpu":
                fns.append(
                    lambda: list(pool.map(lambda p: np.add.reduce(p, dtype=np.uint32), parts))
                )
            best = math.inf
            for fn in fns:
                fn()
                for _ in range(5):
                    t0 = time.perf_counter()
                    fn()
                    best = min(best, time.perf_counter() - t0)
            out[n] = best
    return out


def _fmt(x, spec=".3g", none="-") -> str:
    if x is None:
        return none
    if isinstance(x, bool):
        return "yes" if x else "no"
    return format(x, spec)


def markdown(report: dict) -> str:
    env, bw, cache = report["environment"], report["bandwidth"], report["cache"]
    lines = [
        "# Throughput of the Flash kernel",
        "",
        f"Machine: {env['processor']}, {env['cpu_count']} CPUs; backend **{env['backend']}** "
        f"({', '.join(env['devices'])}); jax {env['jax']}, numpy {env['numpy']}, "
        f"faiss {env['faiss']['version'] if env['faiss'] else 'not installed'}.",
        f"Streaming read measured here: {bw['streaming_B_per_s'] / 1e9:.1f} GB/s "
        f"(numpy 1 thread {bw['numpy_1_thread_B_per_s'] / 1e9:.1f}, all "
        f"{bw['threads']} threads {bw['numpy_all_threads_B_per_s'] / 1e9:.1f}, "
        f"JAX sum {bw['jax_sum_B_per_s'] / 1e9:.1f} GB/s; "
        f"{bw['array_bytes'] / 2**30:.1f} GiB array, best of 3).",
        f"Largest cache: {_fmt(cache['l3_bytes'] and cache['l3_bytes'] / 2**20, '.0f')} MiB "
        f"({cache['source']}): a database fits it up to "
        f"{_fmt(cache['l3_frames'], ',d')} frames.",
        "",
        "Workload: " + report["workload"]["description"],
        "",
        "## Methods",
        "",
    ]
    lines += [f"* `{k}`: {v}" for k, v in report["methods"].items()]
    lines += [
        "",
        "## Results",
        "",
        "Median of `runs` timed calls after one warm-up; `x FAISS` / `x numpy` = the "
        "peer's time / this time (> 1: faster); `%BW` = database bytes per second / "
        "streaming-read bandwidth; `RSS+` = peak RSS during the call minus before.",
        "",
        "| method | N | B | density | median ms | runs | compile s | M cmp/s | DB GB/s "
        "| %BW | ops/byte | RSS MiB | RSS+ MiB | DB in L3 | x FAISS | x numpy |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|",
    ]
    for r in report["results"]:
        lines.append(
            f"| {r['method']} | {r['n_ref']:,} | {r['batch']} | {r['density']} "
            f"| {r['seconds'] * 1e3:.3g} | {r['n_repeats']} | {r['compile_s']:.2f} "
            f"| {r['comparisons_per_s'] / 1e6:.4g} | {r['db_bytes_per_s'] / 1e9:.3g} "
            f"| {100 * r['bandwidth_fraction']:.0f} | {r['int_ops_per_db_byte']:.3g} "
            f"| {r['rss_peak_bytes'] / 2**20:.0f} | {r['rss_extra_bytes'] / 2**20:.0f} "
            f"| {_fmt(r['db_fits_l3'])} | {_fmt(r.get('x_faiss'), '.2f')} "
            f"| {_fmt(r.get('x_numpy'), '.2f')} |"
        )
    lines += ["", "## Targets (issue 7, section 2)", ""]
    if report["targets"]:
        lines += ["| target | N | density | value | met |", "|---|---:|---:|---:|---|"]
        for t in report["targets"]:
            lines.append(
                f"| {t['target']} | {t['n_ref']:,} | {t['density']} | {t['value']:.2f} "
                f"| {'yes' if t['met'] else '**no**'} |"
            )
    else:
        lines.append("No target workload (N = 10^5 / 10^6 with B = 1 / 1024) in this run.")
    lines += [
        "",
        "Database streaming-read times used for the B = 1 bound: "
        + ", ".join(f"N={n:,}: {s * 1e3:.3g} ms" for n, s in report["db_read_s"].items()),
        "",
        "## Scaling of time with N (exponent 1 = linear)",
        "",
        "| method | B | density | sizes | exponent | exponent N >= 10^5 |",
        "|---|---:|---:|---|---:|---:|",
    ]
    for s in report["scaling"]:
        lines.append(
            f"| {s['method']} | {s['batch']} | {s['density']} "
            f"| {', '.join(f'{n:.0e}' for n in s['sizes'])} | {s['exponent']:.2f} "
            f"| {_fmt(s['exponent_n_ge_1e5'], '.2f')} |"
        )
    if report["skipped"]:
        lines += ["", "## Skipped", ""]
        lines += [
            f"* {s['method']} N={s['n_ref']:,} B={s['batch']} density={s['density']}: {s['reason']}"
            for s in report["skipped"]
        ]
    if report["notes"]:
        lines += ["", "## Notes", ""] + [f"* {n}" for n in report["notes"]]
    return "\n".join(lines) + "\n"


def plot(report: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.8), layout="constrained")
    FigureCanvasAgg(fig)
    roof, scale = fig.subplots(1, 2)
    rows = report["results"]
    colors = {"flash": "C0", "faiss": "C1", "numpy": "C2", "matmul": "C3"}
    markers = {1: "o", 64: "s", 1024: "^", 4096: "D"}
    bw = report["bandwidth"]["streaming_B_per_s"]
    xs = [r["int_ops_per_db_byte"] for r in rows] or [1.0]
    x = np.geomspace(min(xs) / 2, max(xs) * 2, 50)
    roof.loglog(x, bw * x, "k--", lw=1, label=f"memory roof {bw / 1e9:.1f} GB/s (measured)")
    if report["environment"]["backend"] == "cpu":
        peak = _PERF_NOTES_WORDS_PER_S * OPS_PER_WORD
        roof.axhline(peak, color="gray", ls=":", lw=1, label="vpopcntd peak (perf-notes, est.)")
    for r in rows:
        if r["density"] != PRIMARY_DENSITY and any(q["density"] == PRIMARY_DENSITY for q in rows):
            continue
        roof.scatter(
            r["int_ops_per_db_byte"], r["int_ops_per_s"], color=colors.get(r["method"], "k"),
            marker=markers.get(r["batch"], "x"), s=14 + 14 * math.log10(r["n_ref"]) - 40,
        )  # fmt: skip
    for m, c in colors.items():
        if any(r["method"] == m for r in rows):
            roof.scatter([], [], color=c, marker="o", label=m)
    roof.set_xlabel("integer ops per database byte (0.75 B)")
    roof.set_ylabel("integer ops / s (525 per comparison)")
    roof.set_title("Roofline (density 170 if measured; larger marker = larger N)")
    roof.legend(fontsize=7)
    groups: dict[tuple, list] = {}
    for r in rows:
        groups.setdefault((r["method"], r["batch"], r["density"]), []).append(r)
    dens = {r["density"] for r in rows}
    shown = PRIMARY_DENSITY if PRIMARY_DENSITY in dens else min(dens, default=0)
    for (m, b, d), rs in sorted(groups.items()):
        if d != shown or len(rs) < 1:
            continue
        rs = sorted(rs, key=lambda r: r["n_ref"])
        scale.loglog(
            [r["n_ref"] for r in rs], [r["seconds"] for r in rs], color=colors.get(m, "k"),
            marker=markers.get(b, "x"), label=f"{m} B={b}",
        )  # fmt: skip
    if rows:
        n = np.array(sorted({r["n_ref"] for r in rows}), float)
        t0 = min(r["seconds"] for r in rows)
        scale.loglog(n, t0 * n / n[0], color="gray", ls=":", lw=1, label="linear in N")
    scale.set_xlabel("database size N (frames)")
    scale.set_ylabel("seconds per batch (median)")
    scale.set_title(f"Scaling with N (density {shown})")
    scale.legend(fontsize=7, ncol=2)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=130)


# --------------------------------------------------------------------------- entry point


def _int_list(text: str) -> list[int]:
    try:
        return [int(float(v)) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from err


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flash-vpr bench",
        description="Throughput study: Flash vs numpy, FAISS IndexBinaryFlat and a dense matmul "
        "(same data, same process, indices checked before timing).",
        epilog="Example: flash-vpr bench --quick   (or: python experiments/throughput.py --quick)",
    )
    p.add_argument("--quick", action="store_true",
                   help="N=1e4,1e5; B=1,64; density 170 (~1 min)")  # fmt: skip
    p.add_argument("--full", action="store_true", help="add N=5.8e6 (streamed in blocks)")
    p.add_argument("--out", type=Path, default=Path("results/throughput"), help="output folder")
    p.add_argument("--methods", default="flash,numpy,faiss,matmul",
                   help="comma-separated subset of " + ",".join(METHODS))  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--query-batch", type=int, default=256, help="flash_match query_batch")
    p.add_argument("--ref-chunk", type=int, default=512, help="prepare_refs ref_chunk")
    p.add_argument("--budget", type=float, default=60.0,
                   help="skip numpy/matmul combos estimated above this many seconds")  # fmt: skip
    p.add_argument("--faiss-budget", type=float, default=300.0,
                   help="the same for FAISS")  # fmt: skip
    p.add_argument(
        "--matmul-memory",
        type=float,
        default=None,
        help="bytes allowed for the unpacked database (default 40%% of free memory)",
    )
    # smaller knobs (tests, experiments)
    hidden = argparse.SUPPRESS
    p.add_argument("--sizes", type=_int_list, default=None, help=hidden)
    p.add_argument("--batches", type=_int_list, default=None,
                   help="query batch sizes (default 1,64,1024)")  # fmt: skip
    p.add_argument("--densities", type=_int_list, default=None, help=hidden)
    p.add_argument("--repeats", type=int, default=5, help=hidden)
    p.add_argument("--slow", type=float, default=2.0, help=hidden)
    p.add_argument("--block", type=int, default=1_000_000, help=hidden)
    p.add_argument("--heavy", type=float, default=5e6, help=hidden)
    p.add_argument("--check-queries", type=int, default=8, help=hidden)
    p.add_argument("--bandwidth-bytes", type=float, default=2 << 30, help=hidden)
    p.add_argument("--quiet", action="store_true", help=hidden)
    return p


def config_from_args(args) -> Config:
    if args.quick:
        sizes, batches, densities = [10_000, 100_000], [1, 64], [PRIMARY_DENSITY]
    else:
        sizes, batches, densities = [10_000, 100_000, 1_000_000], [1, 64, 1024], list(DENSITIES)
    if args.full:
        sizes = sizes + [5_800_000]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(methods) - set(METHODS))
    if unknown or "flash" not in methods:
        raise SystemExit(f"flash-vpr bench: --methods must include flash and be among "
                         f"{', '.join(METHODS)}; got {args.methods!r}")  # fmt: skip
    cfg = Config(
        sizes=sorted(args.sizes or sizes),
        batches=sorted(args.batches or batches),
        densities=args.densities or densities,
        methods=methods,
        repeats=max(1, args.repeats),
        slow_s=args.slow,
        block=args.block,
        seed=args.seed,
        check_queries=max(1, args.check_queries),
        budget_s=args.budget,
        faiss_budget_s=args.faiss_budget,
        heavy=args.heavy,
        matmul_memory=None if args.matmul_memory is None else int(args.matmul_memory),
        bandwidth_bytes=int(args.bandwidth_bytes),
        query_batch=args.query_batch,
        ref_chunk=args.ref_chunk,
        out=args.out,
        quiet=args.quiet,
    )
    bad = [n for n in cfg.sizes + cfg.batches if n < 1]
    if bad or cfg.block < 1:
        raise SystemExit(f"flash-vpr bench: sizes, batches and --block must be >= 1, got {bad}")
    return cfg


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study; returns the exit status (0, or 1 when a peer disagrees)."""
    args = build_parser().parse_args(None if argv is None else list(argv))
    cfg = config_from_args(args)
    t_start = time.perf_counter()
    env = environment()
    globals()["_LOAD_AT_START"] = env["load_average_at_start"]
    print(
        f"flash-vpr bench: jax {env['jax']} backend={env['backend']} devices={env['devices']} "
        f"cpus={env['cpu_count']} numpy {env['numpy']} "
        f"faiss {env['faiss']['version'] if env['faiss'] else 'NOT INSTALLED (peer skipped)'}",
        flush=True,
    )
    if env["backend"] != "cpu":
        cfg.notes.append(
            "numpy and FAISS run on the host CPU; flash and matmul on "
            f"{env['devices'][0]} (their time includes the host -> device copy of the queries)."
        )
    if "faiss" in cfg.methods and not _has_faiss():
        cfg.notes.append("faiss is not installed: the FAISS peer and its ratios are missing.")
    bw = measure_bandwidth(cfg.bandwidth_bytes)
    print(f"streaming read: {bw['streaming_B_per_s'] / 1e9:.1f} GB/s", flush=True)
    study = Study(cfg)
    study.bandwidth = bw["streaming_B_per_s"]
    print(f"L3: {study.l3} bytes ({study.l3_source})", flush=True)
    db_read_s = measure_db_reads(cfg.sizes, cfg.block)
    try:
        study.run()
    except DisagreementError as err:
        print(f"flash-vpr bench: peers disagree, nothing written: {err}", file=sys.stderr)
        return 1
    rows = study.rows
    add_ratios(rows)
    lo, hi = density_range(PRIMARY_DENSITY)
    report = {
        "environment": env,
        "bandwidth": bw,
        "cache": {
            "l3_bytes": study.l3,
            "source": study.l3_source,
            "l3_frames": None if study.l3 is None else study.l3 // FRAME_BYTES,
        },
        "workload": {
            "description": (
                f"packed {WIDTH}x{HEIGHT} frames ({N_PIXELS} px, {N_WORDS} uint32 words, "
                f"{FRAME_BYTES} B); per frame c distinct active pixels, c uniform in "
                f"[d - d//2, d + d//2] (d={PRIMARY_DENSITY}: {lo}..{hi}); seed {cfg.seed}; "
                f"queries independent of the references; N > {cfg.block:,} streamed in blocks."
            ),
            "sizes": cfg.sizes,
            "batches": cfg.batches,
            "densities": {d: DENSITIES.get(d, "custom") for d in cfg.densities},
            "seed": cfg.seed,
            "frame_size": [WIDTH, HEIGHT],
            "n_words": N_WORDS,
            "frame_bytes": FRAME_BYTES,
            "int_ops_per_comparison": OPS_PER_COMPARISON,
            "flash_options": study.options,
            "repeats": cfg.repeats,
            "slow_s": cfg.slow_s,
            "block": cfg.block,
            "check_queries": cfg.check_queries,
        },
        "methods": {m: METHODS[m] for m in cfg.methods},
        "results": rows,
        "db_read_s": {int(k): v for k, v in db_read_s.items()},
        "scaling": scaling(rows),
        "targets": targets(rows, db_read_s),
        "skipped": cfg.skipped,
        "notes": cfg.notes
        + [
            f"process peak RSS {_ru_maxrss() / 2**30:.2f} GiB; "
            f"wall time {time.perf_counter() - t_start:.0f} s",
            f"load average at start {_load()}, at end {_load(os.getloadavg())} "
            "(1/5/15 min; other processes on the machine distort timings)",
        ],
    }
    cfg.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(cfg.out / "throughput.json") as tmp:
        tmp.write_text(json.dumps(report, indent=1, default=_json_default) + "\n")
    with atomic_path(cfg.out / "throughput.md") as tmp:
        tmp.write_text(markdown(report))
    plot(report, cfg.out / "throughput.png")
    print(markdown(report))
    print(f"wrote {cfg.out}/throughput.json, throughput.md, throughput.png", flush=True)
    return 0


def _load(values=None) -> str:
    if values is None:
        values = globals().get("_LOAD_AT_START") or os.getloadavg()
    return "/".join(f"{v:.1f}" for v in values)


def _ru_maxrss() -> int:
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _json_default(obj):
    if isinstance(obj, np.integer | np.floating | np.bool_):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")
