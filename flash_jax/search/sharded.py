"""The Flash search with the reference database sharded over several devices.

How it works. :func:`shard_refs` splits a packed database ``(n_ref, n_words)``
into ``D`` contiguous shards of ``shard_len = ceil(n_ref / D)`` references, one
per device of a 1-D :class:`jax.sharding.Mesh` (axis ``"refs"``) over the
given devices (all visible devices by default); the last shards are padded with
masked (never matching) references. Each shard is laid out on its own device
exactly as :func:`flash_jax.prepare_refs` lays out a whole database, and
the shards are assembled into one global array with a leading device axis,
sharded over the mesh (``NamedSharding(mesh, P("refs"))``).

:func:`sharded_match` runs, under one ``jax.jit`` + ``jax.shard_map``, the
single-device dense kernel (:func:`flash_jax.search.dense.search_block`) on
every shard (queries replicated). It returns, per query, the shard's ``k``
winners as exact triples ``(S, M, index)`` in rank order (``S = |Q AND R|``,
``M = max(|R|, |Q|, 1)`` with RAC, 1 without); the triples of all devices are
``all_gather``-ed and merged by :func:`flash_jax.search.ranking.merge_sorted`
(integer cross-multiplication, then the lowest global index). Shards are
contiguous, so the ``D``-way merge of the ranked lists is the global ranking:
results (indices and float32 scores, ``top_k`` included) are identical to
:func:`flash_jax.flash_match` on one device, bit for bit, including ties
across shard boundaries. The merged result is replicated; it is returned as an
array on the first local device.

:class:`ShardedIndex` wraps *any* layout the same way without ``shard_map``:
one index per device (a slice of the dense frames or of the transposed
bit-rows), each asked for its exact ranked triples, merged on the host with
the same rule.

Conventions are those of :mod:`flash_jax.search`: scores are higher is better,
``indices[query]`` index the full (unsharded) database, ties go to the lowest
reference index, an empty query gets index 0.

Running on a multi-GPU node: nothing to configure, ``shard_refs(refs)`` uses
every device in ``jax.devices()`` (restrict with ``devices=jax.devices()[:2]``
or ``CUDA_VISIBLE_DEVICES``)::

    sharded = shard_refs(packed_refs)          # once
    idx, score = sharded_match(queries, sharded)

Several hosts (multi-controller JAX): start the same program on every host and
call, before anything else touches JAX::

    jax.distributed.initialize(
        coordinator_address="host0:1234", num_processes=N_HOSTS, process_id=RANK
    )

``jax.devices()`` then lists the devices of all hosts and the mesh spans them.
Every process calls ``shard_refs`` with the same full database (a
``np.load(..., mmap_mode="r")`` array is enough: a process only reads and lays
out the rows of the shards of its own devices, so each host holds only its
local shards) and ``sharded_match`` with the same queries; the merge runs on
the devices (``all_gather`` over the mesh), so every process gets the full
result.

What is tested here: one process with 1 CPU device, and 1-4 forced host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``), against the
single-device kernel and a ``Fraction`` reference. Real GPUs and several
processes (``jax.distributed``) are not tested here; the code paths they use
(``make_array_from_single_device_arrays`` with addressable shards only,
``addressable_data``) are the documented multi-controller ones.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from . import ranking
from .checks import (
    check_database,
    check_devices,
    check_flag,
    check_frame_size,
    check_packed,
    check_positive,
    check_same_words,
    check_top_k,
    next_pow2,
)
from .compiled import Compiled
from .dense import LANES, LANES_FROM, prepare_refs, search_block
from .dense import ranked as dense_ranked
from .transposed import build_transposed_index
from .transposed import ranked as transposed_ranked

__all__ = ["ShardedIndex", "ShardedRefs", "shard_refs", "sharded_match"]

AXIS = "refs"  #: name of the mesh axis the references are sharded over


@dataclass(frozen=True)
class ShardedRefs:
    """A reference database split over the devices of a 1-D mesh (see module docstring).

    Attributes:
      words: uint32 ``(D, n_chunks, chunk // row, padded_words, row)``, shard
        ``d`` of the :class:`~flash_jax.search.PreparedRefs` layout on device
        ``d``, sharded over ``mesh`` along axis 0.
      popcounts: int32 ``(D, n_chunks, chunk)``, ``|R|`` per reference.
      shard_sizes: int32 ``(D,)``, real references per shard (the rest is masked).
      offsets: int32 ``(D,)``, global index of each shard's first reference.
      mesh: the 1-D mesh, axis ``"refs"``.
      n_refs: references in the whole database.
      frame_words: words per packed frame.
      shard_len: references per shard (``ceil(n_refs / D)``).
    """

    words: jax.Array
    popcounts: jax.Array
    shard_sizes: jax.Array
    offsets: jax.Array
    mesh: Mesh
    n_refs: int
    frame_words: int
    shard_len: int

    @property
    def n_devices(self) -> int:
        return int(self.mesh.devices.size)

    @property
    def n_words(self) -> int:
        return int(self.frame_words)

    @property
    def chunk(self) -> int:
        return int(self.words.shape[2] * self.words.shape[4])


def shard_refs(packed_refs, *, devices: Sequence[jax.Device] | None = None, ref_chunk: int = 512):
    """Split a packed database into contiguous shards, one per device, and lay each out.

    Args:
      packed_refs: uint32 ``(n_ref, n_words)`` packed reference frames (numpy,
        possibly memory-mapped, or a ``jax.Array``); only the rows of the shards
        of this process's devices are read.
      devices: the devices to shard over, in shard order (default: all of
        ``jax.devices()``, all hosts after ``jax.distributed.initialize``).
      ref_chunk: references per scan step of the per-shard kernel (power of two,
        see :func:`flash_jax.search.prepare_refs`; capped at the shard size
        rounded up to a power of two).

    Returns:
      A :class:`ShardedRefs`.

    Raises:
      TypeError: non-uint32 input.
      ValueError: wrong shape, empty database, empty or repeated ``devices``,
        invalid ``ref_chunk``.
    """
    refs = check_database("refs", packed_refs)
    devices = check_devices(devices)
    n_refs, n_words = (int(x) for x in refs.shape)
    n_dev = len(devices)
    shard_len = -(-n_refs // n_dev)
    starts = [min(d * shard_len, n_refs) for d in range(n_dev)]
    sizes = [min(shard_len, n_refs - s) for s in starts]
    mesh = Mesh(np.array(devices, dtype=object), (AXIS,))
    sharding = NamedSharding(mesh, P(AXIS))

    me = jax.process_index()
    local_words, local_pops = [], []
    shapes = None
    for d, dev in enumerate(devices):
        if dev.process_index != me:
            continue
        block = np.zeros((shard_len, n_words), np.uint32)
        block[: sizes[d]] = np.asarray(refs[starts[d] : starts[d] + sizes[d]])
        # one block per shard: the shard is searched by one scan (inside shard_map)
        prepared = prepare_refs(
            jax.device_put(block, dev), ref_chunk=ref_chunk, ref_block=next_pow2(shard_len)
        )
        (words,), (pops,) = prepared.blocks, prepared.block_popcounts
        local_words.append(jax.device_put(words[None], dev))
        local_pops.append(jax.device_put(pops[None], dev))
        shapes = (words.shape, pops.shape)
    if shapes is None:
        raise ValueError("none of the given devices belongs to this process")
    words = jax.make_array_from_single_device_arrays((n_dev, *shapes[0]), sharding, local_words)
    pops = jax.make_array_from_single_device_arrays((n_dev, *shapes[1]), sharding, local_pops)
    sizes_np = np.asarray(sizes, np.int32)
    offsets_np = np.asarray(starts, np.int32)
    return ShardedRefs(
        words=words,
        popcounts=pops,
        shard_sizes=jax.make_array_from_callback((n_dev,), sharding, lambda i: sizes_np[i]),
        offsets=jax.make_array_from_callback((n_dev,), sharding, lambda i: offsets_np[i]),
        mesh=mesh,
        n_refs=n_refs,
        frame_words=n_words,
        shard_len=shard_len,
    )


# --------------------------------------------------------------------------- per shard


def _sharded_impl(queries, words, pops, sizes, offsets, *, mesh, rac, top_k, wide, lanes):
    def per_shard(queries, words, pops, sizes, offsets):
        words, pops, n_local, offset = words[0], pops[0], sizes[0], offsets[0]
        best = search_block(
            queries, words, pops, n_local, rac=rac, top_k=top_k, wide=wide, lanes=lanes
        )
        s, m, i = (x.reshape(queries.shape[0], top_k) for x in best)
        real = s >= 0  # masked (padding) entries have s = -1
        g = jnp.where(real, i + offset, ranking.INVALID_INDEX)
        m = jnp.where(real, m, 1)
        everything = tuple(lax.all_gather(x, AXIS) for x in (s, m, g))  # (D, n_q, k)
        s, m, g = ranking.merge_sorted(everything, top_k, wide=wide)
        q_pop = jnp.sum(lax.population_count(queries), axis=1, dtype=jnp.int32)
        return g, ranking.scores(s, m, q_pop, rac=rac)

    return jax.shard_map(
        per_shard,
        mesh=mesh,
        in_specs=(P(), P(AXIS), P(AXIS), P(AXIS), P(AXIS)),
        out_specs=(P(), P()),
        check_vma=False,  # the kernel's scan carries start unvarying; outputs are replicated
    )(queries, words, pops, sizes, offsets)


_sharded_kernel = Compiled(_sharded_impl, ("mesh", "rac", "top_k", "wide", "lanes"))


def sharded_match(
    queries,
    sharded: ShardedRefs,
    *,
    rac: bool = True,
    top_k: int | None = None,
    query_batch: int = 256,
) -> tuple[jax.Array, jax.Array]:
    """Best reference(s) for every query over a sharded database; equals :func:`flash_match`.

    Args:
      queries: uint32 ``(n_query, n_words)`` packed query frames (the same on
        every process).
      sharded: a :class:`ShardedRefs` from :func:`shard_refs`.
      rac: apply Reference Activity Compensation (default True).
      top_k: None for the single best match; an int for the ``top_k`` best in
        exact rank order (supported exactly: each shard finds its top ``k``,
        a ``D``-way exact merge takes the global top ``k``).
      query_batch: queries per compiled call (last batch padded), as in
        :func:`flash_match`.

    Returns:
      ``(indices, scores)``: int32 and float32, shape ``(n_query,)`` (or
      ``(n_query, top_k)``), ``indices[query]`` into the full database, on the
      first local device; identical to ``flash_match(queries, refs, rac=rac,
      top_k=top_k)`` bit for bit.

    Raises:
      TypeError: non-uint32 queries or ``sharded`` not a :class:`ShardedRefs`.
      ValueError: wrong ndim, different word counts, invalid ``top_k`` or
        ``top_k`` larger than the database, invalid ``query_batch``.
    """
    if not isinstance(sharded, ShardedRefs):
        raise TypeError(
            f"sharded must be a ShardedRefs from shard_refs, got {type(sharded).__name__}"
        )
    rac = check_flag("rac", rac)
    queries = check_packed("queries", queries)
    check_same_words(queries.shape[1], sharded.n_words, "the references have")
    k = check_top_k(top_k, sharded.n_refs)
    query_batch = check_positive("query_batch", query_batch)
    n_query = int(queries.shape[0])
    out_shape = (n_query,) if top_k is None else (n_query, int(k))
    first = sharded.mesh.local_devices[0]
    if n_query == 0:
        zeros = functools.partial(jnp.zeros, out_shape, device=first)
        return zeros(dtype=jnp.int32), zeros(dtype=jnp.float32)
    batch = int(min(query_batch, n_query))
    lanes = batch >= LANES_FROM
    if lanes:
        batch = -(-batch // LANES) * LANES
    wide = ranking.needs_wide(sharded.n_words * 32)
    cpu = {d.platform for d in sharded.mesh.devices.flat} == {"cpu"}
    replicated = NamedSharding(sharded.mesh, P())
    host = np.asarray(queries)
    indices, scores = [], []
    for start in range(0, n_query, batch):
        block = np.zeros((batch, sharded.n_words), np.uint32)
        valid = min(batch, n_query - start)
        block[:valid] = host[start : start + valid]
        block = jax.make_array_from_callback(block.shape, replicated, lambda i, b=block: b[i])
        idx, score = _sharded_kernel(
            block,
            sharded.words,
            sharded.popcounts,
            sharded.shard_sizes,
            sharded.offsets,
            mesh=sharded.mesh,
            rac=bool(rac),
            top_k=int(k),
            wide=wide,
            lanes=lanes,
            on_cpu=cpu,
        )
        indices.append(idx.addressable_data(0)[:valid])
        scores.append(score.addressable_data(0)[:valid])
    return (
        jnp.concatenate(indices).reshape(out_shape),
        jnp.concatenate(scores).reshape(out_shape),
    )


# --------------------------------------------------------------------------- any index


@dataclass(frozen=True)
class ShardedIndex:
    """Any index split over several devices: contiguous shards, one index per device.

    Each device holds the index (dense or transposed layout) of one
    contiguous slice of the references, e.g. a slice of the bit-rows'
    columns for the transposed layout. :meth:`search` asks every shard for
    its exact ranked winners ``(S, M, index)`` and merges them with the one
    rule of :mod:`flash_jax.search.ranking` (lists in rank order, ties to the
    lowest global index), so the results equal one index over the whole
    database, bit for bit. The shards are searched one after the other from
    this process (their devices run asynchronously where the layout allows);
    for the dense layout under one ``shard_map`` see :func:`shard_refs`.

    Attributes:
      shards: one index per device, in reference order.
      offsets: global index of each shard's first reference.
      n_refs: references in the whole database.
      frame_words: words per packed frame.
      frame_size: ``(width, height)`` when built with one, else None.
      layout: ``"dense"`` or ``"transposed"``.
    """

    shards: tuple
    offsets: tuple[int, ...]
    n_refs: int
    frame_words: int
    frame_size: tuple[int, int] | None = None
    layout: str = "dense"

    @classmethod
    def build(
        cls,
        packed_refs,
        *,
        frame_size=None,
        layout: str = "dense",
        devices: Sequence[jax.Device] | None = None,
    ) -> ShardedIndex:
        """Split ``packed_refs`` into ``len(devices)`` contiguous shards and build each.

        Args:
          packed_refs: uint32 ``(n_ref, n_words)`` packed references.
          frame_size: optional ``(width, height)`` (see :meth:`DenseIndex.build`).
          layout: ``"dense"`` (:class:`~flash_jax.search.DenseIndex` per shard)
            or ``"transposed"`` (:class:`~flash_jax.search.TransposedIndex`).
          devices: the devices, in shard order (default: ``jax.devices()``);
            a shard is never empty, so at most ``n_ref`` devices are used.
        """
        if layout not in ("dense", "transposed"):
            raise ValueError(f"layout must be 'dense' or 'transposed', got {layout!r}")
        refs = np.asarray(check_database("packed_refs", packed_refs))
        devices = check_devices(devices)
        devices = devices[: refs.shape[0]]
        shard_len = -(-refs.shape[0] // len(devices))
        shards, offsets = [], []
        for d, dev in enumerate(devices):
            lo = d * shard_len
            part = refs[lo : lo + shard_len]
            if len(part) == 0:
                break
            with jax.default_device(dev):
                if layout == "dense":
                    shard = prepare_refs(part, frame_size=frame_size)
                else:
                    shard = build_transposed_index(part, frame_size=frame_size)
            shards.append(shard)
            offsets.append(lo)
        return cls(
            shards=tuple(shards),
            offsets=tuple(offsets),
            n_refs=int(refs.shape[0]),
            frame_words=int(refs.shape[1]),
            frame_size=None if frame_size is None else (int(frame_size[0]), int(frame_size[1])),
            layout=layout,
        )

    @property
    def n_words(self) -> int:
        return int(self.frame_words)

    def search(
        self, queries, *, k: int | None = None, rac: bool = True, frame_size=None
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference(s) of every query over all shards (see :meth:`DenseIndex.search`)."""
        rac = check_flag("rac", rac)
        queries = np.asarray(check_packed("queries", queries))
        check_same_words(queries.shape[1], self.n_words, "the index has")
        check_frame_size(frame_size, self.frame_size)
        kk = check_top_k(k, self.n_refs, name="k")
        n_query = queries.shape[0]
        out_shape = (n_query,) if k is None else (n_query, kk)
        q_pop = np.bitwise_count(queries).sum(axis=1, dtype=np.int64)
        lists = []
        for shard, offset in zip(self.shards, self.offsets, strict=True):
            local_k = min(kk, shard.n_refs)
            fn = dense_ranked if self.layout == "dense" else transposed_ranked
            s, m, i = fn(queries, shard, k=local_k, rac=rac)
            lists.append((s, m, i + offset))
        s, m, idx = (np.concatenate(col, axis=1) for col in zip(*lists, strict=True))
        best = [ranking.host_rank(s[q], m[q], idx[q], kk) for q in range(n_query)]
        s, m, idx = (
            np.array([b[f] for b in best], np.int64).reshape(n_query, kk) for f in range(3)
        )
        score = ranking.host_scores(s, m, q_pop, rac=rac)
        return (
            jnp.asarray(idx.astype(np.int32).reshape(out_shape)),
            jnp.asarray(score.reshape(out_shape)),
        )
