"""The Flash search with the reference database sharded over several devices.

How it works. :func:`shard_refs` splits a packed database ``(n_ref, n_words)``
into ``D`` contiguous shards of ``shard_len = ceil(n_ref / D)`` references, one
per device of a 1-D :class:`jax.sharding.Mesh` (axis ``"refs"``) over the
given devices (all visible devices by default); the last shards are padded with
masked (never matching) references. Each shard is laid out on its own device
exactly as :func:`flash_jax.search.prepare_refs` lays out a whole database, and
the shards are assembled into one global array with a leading device axis,
sharded over the mesh (``NamedSharding(mesh, P("refs"))``).

:func:`sharded_match` runs, under one ``jax.jit`` + ``jax.shard_map``, the
single-device kernel of :mod:`flash_jax.search` on every shard (queries
replicated). Each device then recomputes, for its ``k`` winners per query, the
exact triple ``(S, M, global index)`` (``S = |Q AND R|``, ``M = max(|R|, |Q|,
1)`` with RAC, 1 without; a gather of ``k`` frames, cheap), the triples of all
devices are ``all_gather``-ed and merged with the kernel's exact rule: integer
cross-multiplication ``S1 * M2 > S2 * M1``, then the lowest global index. A
shard's list is already in exact rank order with ties at its lowest index, and
shards are contiguous, so a ``D``-way merge of the sorted lists gives the global
ranking: results (indices and float32 scores, ``top_k`` included) are identical
to :func:`flash_jax.flash_match` on one device, bit for bit, including ties
across shard boundaries. The merged result is replicated; it is returned as an
array on the first local device.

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

from ._chunks import check_positive, check_same_words, check_top_k, next_pow2
from ._compile import CPU_OPTIONS
from .search import (
    _INVALID_INDEX,
    _LANES,
    _LANES_FROM,
    _SMALL_PRODUCTS,
    _better,
    _check_packed,
    _search_impl,
    prepare_refs,
)

__all__ = ["ShardedRefs", "shard_refs", "sharded_match"]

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
    refs = _check_packed("refs", packed_refs)
    if refs.shape[0] == 0:
        raise ValueError("the reference database is empty")
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty: give at least one device")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices must be distinct, got {devices}")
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


def _winner_triples(queries, words, pops, local_idx, n_local, offset, *, rac):
    """Exact ``(S, M, global index)`` of each query's local winners ``local_idx (n_q, k)``.

    A shard with fewer than ``k`` real references has only that many valid
    entries, first in its ranked list (real overlaps are >= 0, masked ones -1);
    the kernel fills the rest of the list with masked or repeated entries, so
    positions past the shard's size (and indices past it) become ``(-1, 1,
    INVALID)``, which every real candidate beats.
    """
    _, n_rows, width, row = words.shape
    chunk = n_rows * row
    n_q, n_words = queries.shape
    q = jnp.pad(queries, ((0, 0), (0, width - n_words))) if width > n_words else queries
    rank = lax.broadcasted_iota(jnp.int32, local_idx.shape, 1)
    valid = (rank < n_local) & (local_idx >= 0) & (local_idx < n_local)
    i = jnp.where(valid, local_idx, 0)
    c, j = i // chunk, i % chunk
    frames = words[c, j // row, :, j % row]  # (n_q, k, width)
    s = jnp.sum(lax.population_count(q[:, None, :] & frames), axis=-1, dtype=jnp.int32)
    if rac:
        q_pop = jnp.sum(lax.population_count(queries), axis=1, dtype=jnp.int32)
        m = jnp.maximum(jnp.maximum(pops[c, j], q_pop[:, None]), 1)
    else:
        m = jnp.ones_like(s)
    s = jnp.where(valid, s, -1)
    m = jnp.where(valid, m, 1)
    g = jnp.where(valid, local_idx + offset, _INVALID_INDEX)
    return s, m, g


def _merge_sorted(cands, k: int, *, wide: bool):
    """Exact ``D``-way merge of per-shard ranked lists, each field ``(D, n_q, k)``.

    Returns the global top ``k`` per query, each field ``(n_q, k)``: round ``r``
    compares the heads of the ``D`` lists with the kernel's exact rule and
    advances the winning list.
    """
    n_dev, n_q, _ = cands[0].shape
    fields = tuple(jnp.moveaxis(x, 0, 1) for x in cands)  # (n_q, D, k)
    sentinel = (-1, 1, _INVALID_INDEX, 0.0)

    def round_(r, state):
        ptr, out = state
        heads = []
        for x, fill in zip(fields, sentinel, strict=True):
            h = jnp.take_along_axis(x, jnp.minimum(ptr, k - 1)[:, :, None], axis=2)[:, :, 0]
            heads.append(jnp.where(ptr < k, h, jnp.asarray(fill, x.dtype)))
        best = tuple(h[:, 0] for h in heads)
        best_d = jnp.zeros((n_q,), jnp.int32)
        for d in range(1, n_dev):
            cand = tuple(h[:, d] for h in heads)
            take = _better(cand[:3], best[:3], wide=wide)
            best = tuple(jnp.where(take, a, b) for a, b in zip(cand, best, strict=True))
            best_d = jnp.where(take, d, best_d)
        ptr = ptr + (jnp.arange(n_dev, dtype=jnp.int32)[None, :] == best_d[:, None]).astype(
            jnp.int32
        )
        out = tuple(o.at[:, r].set(b) for o, b in zip(out, best, strict=True))
        return ptr, out

    out0 = tuple(jnp.zeros((n_q, k), x.dtype) for x in fields)
    _, out = lax.fori_loop(0, k, round_, (jnp.zeros((n_q, n_dev), jnp.int32), out0))
    return out


def _sharded_impl(queries, words, pops, sizes, offsets, *, mesh, rac, top_k, wide, lanes):
    def per_shard(queries, words, pops, sizes, offsets):
        words, pops, n_local, offset = words[0], pops[0], sizes[0], offsets[0]
        idx, score = _search_impl(
            queries, words, pops, n_local, rac=rac, top_k=top_k, wide=wide, lanes=lanes
        )
        idx = idx.reshape(queries.shape[0], top_k)
        score = score.reshape(queries.shape[0], top_k)
        s, m, g = _winner_triples(queries, words, pops, idx, n_local, offset, rac=rac)
        everything = tuple(lax.all_gather(x, AXIS) for x in (s, m, g, score))  # (D, n_q, k)
        _, _, g, score = _merge_sorted(everything, top_k, wide=wide)
        return g, score

    return jax.shard_map(
        per_shard,
        mesh=mesh,
        in_specs=(P(), P(AXIS), P(AXIS), P(AXIS), P(AXIS)),
        out_specs=(P(), P()),
        check_vma=False,  # the kernel's scan carries start unvarying; outputs are replicated
    )(queries, words, pops, sizes, offsets)


_STATIC = ("mesh", "rac", "top_k", "wide", "lanes")
_sharded_cpu = jax.jit(_sharded_impl, static_argnames=_STATIC, compiler_options=CPU_OPTIONS)
_sharded_any = jax.jit(_sharded_impl, static_argnames=_STATIC)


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
    queries = _check_packed("queries", queries)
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
    lanes = batch >= _LANES_FROM
    if lanes:
        batch = -(-batch // _LANES) * _LANES
    wide = sharded.n_words * 32 > _SMALL_PRODUCTS
    platforms = {d.platform for d in sharded.mesh.devices.flat}
    kernel = _sharded_cpu if platforms == {"cpu"} else _sharded_any
    replicated = NamedSharding(sharded.mesh, P())
    host = np.asarray(queries)
    indices, scores = [], []
    for start in range(0, n_query, batch):
        block = np.zeros((batch, sharded.n_words), np.uint32)
        valid = min(batch, n_query - start)
        block[:valid] = host[start : start + valid]
        block = jax.make_array_from_callback(block.shape, replicated, lambda i, b=block: b[i])
        idx, score = kernel(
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
        )
        indices.append(idx.addressable_data(0)[:valid])
        scores.append(score.addressable_data(0)[:valid])
    return (
        jnp.concatenate(indices).reshape(out_shape),
        jnp.concatenate(scores).reshape(out_shape),
    )
