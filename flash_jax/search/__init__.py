"""The Flash search engine: exact RAC top-k over a packed reference database.

One interface for every layout (FAISS's habit), the :class:`Index` contract
of :mod:`~flash_jax.search.index`: an index is built once from packed
references, with its layout options fixed, and searched many times,

    index = DenseIndex.build(packed_refs, frame_size=(86, 65))  # or TransposedIndex,
    indices, scores = index.search(queries, k=None, rac=True)    # HybridIndex, ShardedIndex
    s, m, idx = index.ranked(queries, k=5, rac=True)             # the exact winners

with identical semantics and results for every layout: int32 indices and
float32 scores ``S_w`` (``S`` without RAC), ``(n_query,)`` for ``k=None`` or
``(n_query, k)`` in rank order; ties go to the lowest reference index; an
empty query gets index 0 and score 0. :func:`flash_match` is the one-shot
functional form (it lays raw references out on every call).

Modules, top-down:

* :mod:`~flash_jax.search.index`: the :class:`Index` contract;

* :mod:`~flash_jax.search.ranking`: the exact ranking rule, block and top-k
  merges (JAX, with numpy twins for the host paths);
* :mod:`~flash_jax.search.dense`: one packed frame per reference
  (:class:`DenseIndex`, :func:`flash_match`);
* :mod:`~flash_jax.search.transposed` (+ ``transposed_programs``): one
  bit-row per pixel, for sparse queries (:class:`TransposedIndex`);
* :mod:`~flash_jax.search.pruned`: group bounds over the transposed index,
  survivors ranked on the host, for distinctive places (:class:`PrunedIndex`);
* :mod:`~flash_jax.search.choice`: the layout choice, a :class:`CostModel`
  measured on the machine at hand;
* :mod:`~flash_jax.search.hybrid`: both layouts, chosen per batch
  (:class:`HybridIndex`);
* :mod:`~flash_jax.search.sharded`: any index split over several devices
  (:class:`ShardedIndex`; :func:`shard_refs` / :func:`sharded_match` for the
  dense layout under one ``shard_map``);
* :mod:`~flash_jax.search.count`: the count baselines (SAD, Zoom) under the
  same contract, lower is better (:class:`CountIndex`);
* :mod:`~flash_jax.search.distributed`: one database split over several
  processes and hosts, on JAX's multi-controller runtime
  (:class:`DistributedIndex`, ``initialize``, ``process_slice``);
* :mod:`~flash_jax.search.checks`, :mod:`~flash_jax.search.compiled`: the
  argument checks and the per-backend compilation shared by all of them.
"""

from .choice import CostModel as CostModel
from .choice import Rates as Rates
from .choice import measure_rates as measure_rates
from .choice import measured_model as measured_model
from .choice import prefer_transposed as prefer_transposed
from .count import CountIndex as CountIndex
from .dense import DenseIndex as DenseIndex
from .dense import flash_match as flash_match
from .dense import flash_overlaps as flash_overlaps
from .dense import flash_scores as flash_scores
from .dense import prepare_refs as prepare_refs
from .distributed import DistributedIndex as DistributedIndex
from .hybrid import LAYOUTS as LAYOUTS
from .hybrid import HybridIndex as HybridIndex
from .index import Index as Index
from .index import check_query_frame_size as check_query_frame_size
from .pruned import PrunedIndex as PrunedIndex
from .sharded import ShardedIndex as ShardedIndex
from .sharded import ShardedRefs as ShardedRefs
from .sharded import shard_refs as shard_refs
from .sharded import sharded_match as sharded_match
from .transposed import TransposedIndex as TransposedIndex
from .transposed import build_transposed_index as build_transposed_index
from .transposed import transposed_match as transposed_match

__all__ = [
    "LAYOUTS",
    "CostModel",
    "CountIndex",
    "Rates",
    "DenseIndex",
    "DistributedIndex",
    "HybridIndex",
    "Index",
    "PrunedIndex",
    "ShardedIndex",
    "ShardedRefs",
    "TransposedIndex",
    "build_transposed_index",
    "check_query_frame_size",
    "flash_match",
    "flash_overlaps",
    "flash_scores",
    "measure_rates",
    "measured_model",
    "prefer_transposed",
    "prepare_refs",
    "shard_refs",
    "sharded_match",
    "transposed_match",
]
