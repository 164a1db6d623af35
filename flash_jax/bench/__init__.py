"""Throughput study: the Flash kernel vs numpy, FAISS and a dense matmul (a script, not a test).

A subpackage of its own that the library core never imports (so that
``flash-vpr bench`` works from an installed wheel), split by job:
:mod:`~flash_jax.bench.workload` (the frames), :mod:`~flash_jax.bench.reference`
(exact references and the peers' checks), :mod:`~flash_jax.bench.peers`,
:mod:`~flash_jax.bench.machine` (RSS, cache, bandwidth),
:mod:`~flash_jax.bench.measure` (one timing), :mod:`~flash_jax.bench.study`
(the grid), :mod:`~flash_jax.bench.report` (tables, plot) and
:mod:`~flash_jax.bench.cli` (arguments, output). It prints progress and
tables; the library modules do not.

Every figure is measured in one process, on the same data, after every peer has
been checked to return the expected indices. Run it with

    flash-vpr bench            # the default grid
    flash-vpr bench --quick    # N = 10^4, 10^5; B = 1, 64
    flash-vpr bench --full     # adds N = 5.8 x 10^6 (streamed)

(in a source checkout ``python experiments/throughput.py`` takes the same
options) and, on a GPU machine (no code change: the backend is JAX's default; numpy and
FAISS stay on the host CPU and skip sizes that would exceed their time budget):

    pip install -U "jax[cuda12]" faiss-cpu psutil
    flash-vpr bench --full --batches 1,64,1024,4096 --out results/throughput_gpu

Grid: N x B x density, except that combinations with ``N B > --heavy`` (5e6)
run at the primary density 170 only (the dense kernels' work does not depend on
the density, so the other densities would add time and no information), and numpy / matmul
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

* ``flash``: :func:`flash_jax.flash_match` with RAC: the index of the
  best Flash score ``S_w = |Q| S / max(|R|, |Q|)``, ``S = popcount(Q AND R)``,
  exact, ties to the lowest index. The database is laid out once
  (:func:`~flash_jax.prepare_refs`, reported as ``setup_s``).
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
``workload``, ``methods``, ``results``, ``scaling``, ``peak_words_per_s`` (the
``--peak-words-per-s`` given, or null), ``targets``, ``skipped``,
``notes``), ``throughput.md`` (the same as tables) and ``throughput.png``
(roofline and scaling with N).
"""

from .cli import main as main
from .peers import make_peers as make_peers
from .reference import check_faiss as check_faiss
from .reference import check_indices as check_indices
from .reference import faiss_hammings as faiss_hammings
from .reference import merge_best as merge_best
from .reference import numpy_match as numpy_match
from .reference import numpy_overlaps as numpy_overlaps
from .reference import reference_match as reference_match
from .reference import winner_scores as winner_scores
from .workload import DENSITIES as DENSITIES
from .workload import GEN_ROWS as GEN_ROWS
from .workload import METHODS as METHODS
from .workload import N_PIXELS as N_PIXELS
from .workload import N_WORDS as N_WORDS
from .workload import DisagreementError as DisagreementError
from .workload import density_range as density_range
from .workload import generate_frames as generate_frames
from .workload import popcounts as popcounts

__all__ = [
    "DENSITIES",
    "METHODS",
    "DisagreementError",
    "check_faiss",
    "check_indices",
    "density_range",
    "generate_frames",
    "main",
    "merge_best",
    "numpy_match",
    "numpy_overlaps",
    "reference_match",
]
