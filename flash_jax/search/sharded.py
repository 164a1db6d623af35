"""The Flash search with the reference database sharded over several devices.

Two forms: :class:`ShardedIndex` (any index type, one per device, the usual
``build`` / ``search`` interface) and :func:`shard_refs` + :func:`sharded_match`
(the dense layout under one ``jax.jit`` + ``shard_map``, which also spans
several hosts).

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
results (indices and float32 scores, top-k included) are identical to
:func:`flash_jax.flash_match` on one device, bit for bit, including ties
across shard boundaries. The merged result is replicated; it is returned as an
array on the first local device.

:class:`ShardedIndex` wraps *any* index the same way without ``shard_map``
(as faiss's ``IndexShards``): one index per device (a slice of the dense
frames, of the transposed bit-rows, a :class:`~flash_jax.search.HybridIndex`
with its own layout choice, or any object with the ``n_refs`` and ``ranked``
of :class:`flash_jax.search.Index`), each asked, in its own host thread when
the shards are on several devices, for its exact ranked triples, merged on
the host with the one rule of :mod:`flash_jax.search.ranking`.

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
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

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
    check_packed,
    check_positive,
    check_same_words,
    check_top_k,
    next_pow2,
)
from .compiled import Compiled
from .dense import LANES, LANES_FROM, DenseIndex, prepare_refs, search_block
from .hybrid import HybridIndex
from .transposed import TransposedIndex

__all__ = [
    "SHARD_LAYOUTS",
    "ShardedIndex",
    "ShardedRefs",
    "shard_refs",
    "sharded_match",
]

AXIS = "refs"  #: name of the mesh axis the references are sharded over


@dataclass(frozen=True)
class ShardedRefs:
    """A reference database split over the devices of a 1-D mesh (see module docstring).

    Attributes:
      words: uint32 ``(D, n_chunks, chunk // row, padded_words, row)``, shard
        ``d`` of the :class:`~flash_jax.search.DenseIndex` layout on device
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
    k: int | None = None,
    query_batch: int = 256,
) -> tuple[jax.Array, jax.Array]:
    """Best reference(s) for every query over a sharded database; equals :func:`flash_match`.

    Args:
      queries: uint32 ``(n_query, n_words)`` packed query frames (the same on
        every process).
      sharded: a :class:`ShardedRefs` from :func:`shard_refs`.
      rac: apply Reference Activity Compensation (default True).
      k: None for the single best match; an int for the ``k`` best in
        exact rank order (supported exactly: each shard finds its top ``k``,
        a ``D``-way exact merge takes the global top ``k``).
      query_batch: queries per compiled call (last batch padded), as in
        :func:`flash_match`.

    Returns:
      ``(indices, scores)``: int32 and float32, shape ``(n_query,)`` (or
      ``(n_query, k)``), ``indices[query]`` into the full database, on the
      first local device; identical to ``flash_match(queries, refs, rac=rac,
      k=k)`` bit for bit.

    Raises:
      TypeError: non-uint32 queries or ``sharded`` not a :class:`ShardedRefs`.
      ValueError: wrong ndim, different word counts, invalid ``k`` or
        ``k`` larger than the database, invalid ``query_batch``.
    """
    if not isinstance(sharded, ShardedRefs):
        raise TypeError(
            f"sharded must be a ShardedRefs from shard_refs, got {type(sharded).__name__}"
        )
    rac = check_flag("rac", rac)
    queries = check_packed("queries", queries)
    check_same_words(queries.shape[1], sharded.n_words, "the references have")
    kk = check_top_k(k, sharded.n_refs)
    query_batch = check_positive("query_batch", query_batch)
    n_query = int(queries.shape[0])
    out_shape = (n_query,) if k is None else (n_query, kk)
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
            top_k=kk,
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

SHARD_LAYOUTS = ("dense", "transposed", "hybrid")  #: the ``layout`` names of ShardedIndex.build
_BUILDERS = {"dense": DenseIndex, "transposed": TransposedIndex, "hybrid": HybridIndex}


def layout_builder(layout) -> tuple[type, str]:
    """``(index class, name)`` of a part's ``layout``: a name of :data:`SHARD_LAYOUTS`, or
    an index class with ``build(packed, *, frame_size, **options)`` (named by its class).

    Raises:
      ValueError: an unknown layout name.
      TypeError: neither a name nor a class with ``build``.
    """
    if isinstance(layout, str):
        if layout not in SHARD_LAYOUTS:
            raise ValueError(f"layout must be one of {SHARD_LAYOUTS} or an index class, "
                             f"got {layout!r}")  # fmt: skip
        return _BUILDERS[layout], layout
    if isinstance(layout, type) and callable(getattr(layout, "build", None)):
        return layout, layout.__name__
    raise TypeError(f"layout must be a layout name or an index class, got {layout!r}")


def _shard_sizes(n_refs: int, n_devices: int, shard_sizes) -> list[int]:
    """References per shard: ``shard_sizes`` checked, or ``ceil(n / D)`` each (the last
    shards smaller; never an empty shard, so at most ``n_refs`` shards)."""
    if shard_sizes is None:
        n_shards = min(n_devices, n_refs)
        size = -(-n_refs // n_shards)
        sizes = [min(size, n_refs - d * size) for d in range(n_shards)]
        return [s for s in sizes if s > 0]
    try:
        sizes = [check_positive("each shard size", s) for s in shard_sizes]
    except TypeError:
        raise TypeError(f"shard_sizes must be a sequence of ints, got {shard_sizes!r}") from None
    if len(sizes) != n_devices:
        raise ValueError(f"shard_sizes has {len(sizes)} sizes for {n_devices} devices")
    if sum(sizes) != n_refs:
        raise ValueError(f"shard_sizes sum to {sum(sizes)}, the database has {n_refs} references")
    return sizes


def _check_shard(shard) -> None:
    """TypeError unless ``shard`` gives exact winners (``n_refs`` and ``ranked``)."""
    if not callable(getattr(shard, "ranked", None)) or not hasattr(shard, "n_refs"):
        raise TypeError(
            "a sharded index needs exact (s, m, idx) winners from each shard: an index "
            "with n_refs and a ranked(queries, *, k, rac) method (flash_jax.search.Index), "
            f"got {type(shard).__name__}"
        )
    if getattr(shard, "higher_is_better", True) is not True:
        raise TypeError(
            f"a sharded index merges Flash rankings (higher is better); "
            f"{type(shard).__name__} ranks lower first"
        )


@dataclass(frozen=True)
class ShardedIndex:
    """Any index split over several devices: contiguous shards, one index per device.

    Satisfies :class:`flash_jax.search.Index`. Shard ``d`` holds references
    ``offsets[d] .. offsets[d] + shards[d].n_refs - 1`` as an index of its
    own (dense frames, transposed bit-rows, both with their own layout
    choice, or any object with ``n_refs`` and the ``ranked`` method of the
    index contract), every array of it on ``devices[d]``. :meth:`ranked`
    asks every shard for its exact ranked winners ``(S, M, local index)``,
    offsets the indices to global ones and merges the per-shard lists with
    the one rule of :mod:`flash_jax.search.ranking`
    (:func:`~flash_jax.search.ranking.host_rank`: exact ``S / M``, ties to the
    lowest global index), so the results, top-k included, equal one index
    over the whole database bit for bit.

    Concurrency: with ``concurrent`` each shard is searched in its own host
    thread, so every device's work is dispatched before any result is
    awaited, and a layout that ranks on the host (the transposed index on CPU)
    overlaps its host work with the other shards' device work (JAX and the
    numpy kernels release the GIL); otherwise the shards are searched in
    turn. Memory: the sum of the shards' layouts, each on its device (see
    the layout's docstring); a search holds ``k`` triples per query and shard
    on the host.

    Attributes:
      shards: one index per shard, in reference order.
      offsets: global index of each shard's first reference.
      n_refs: references in the whole database.
      frame_words: words per packed frame.
      frame_size: ``(width, height)`` when built with one, else None.
      layout: the shards' layout: ``"dense"``, ``"transposed"``, ``"hybrid"``,
        or the name of the shards' class.
      devices: the device of each shard (None where not known).
      concurrent: search the shards in one thread each; None = when they
        are on more than one device.
    """

    shards: tuple
    offsets: tuple[int, ...]
    n_refs: int
    frame_words: int
    frame_size: tuple[int, int] | None = None
    layout: str = "dense"
    devices: tuple | None = None
    concurrent: bool | None = field(default=None)

    def __post_init__(self):
        for shard in self.shards:
            _check_shard(shard)
        if self.concurrent is not None:
            object.__setattr__(self, "concurrent", check_flag("concurrent", self.concurrent))

    @classmethod
    def from_shards(
        cls, shards: Sequence, *, frame_size=None, devices=None, concurrent: bool | None = None
    ) -> ShardedIndex:
        """A sharded index over existing indexes, in reference order (faiss ``IndexShards``).

        Args:
          shards: indexes with ``n_refs``, ``n_words`` and ``ranked`` (the
            contract of :mod:`flash_jax.search.index`), all of the same
            ``n_words``; shard ``d`` holds the references after those of
            shards ``0 .. d - 1``.
          frame_size, devices, concurrent: as the attributes.

        Raises:
          TypeError: a shard without exact winners. ValueError: no shard, or
          shards of different word counts.
        """
        shards = tuple(shards)
        if not shards:
            raise ValueError("shards is empty: give at least one index")
        for shard in shards:
            _check_shard(shard)
        words = {int(shard.n_words) for shard in shards}
        if len(words) != 1:
            raise ValueError(f"the shards have different words per frame: {sorted(words)}")
        offsets = tuple(int(x) for x in np.cumsum([0] + [s.n_refs for s in shards[:-1]]))
        return cls(
            shards=shards,
            offsets=offsets,
            n_refs=int(sum(s.n_refs for s in shards)),
            frame_words=words.pop(),
            frame_size=None if frame_size is None else (int(frame_size[0]), int(frame_size[1])),
            layout=type(shards[0]).__name__,
            devices=None if devices is None else tuple(devices),
            concurrent=concurrent,
        )

    @classmethod
    def build(
        cls,
        packed_refs,
        *,
        frame_size=None,
        layout="dense",
        devices: Sequence[jax.Device] | None = None,
        shard_sizes: Sequence[int] | None = None,
        index_options: dict | None = None,
        concurrent: bool | None = None,
    ) -> ShardedIndex:
        """Split ``packed_refs`` into contiguous shards, one per device, and build each there.

        Args:
          packed_refs: uint32 ``(n_ref, n_words)`` packed references (numpy,
            possibly memory-mapped: a shard's rows are read while it is built).
          frame_size: optional ``(width, height)`` (see :meth:`DenseIndex.build`).
          layout: ``"dense"`` (:class:`~flash_jax.search.DenseIndex` per shard),
            ``"transposed"`` (:class:`~flash_jax.search.TransposedIndex`: each
            device holds the bit-rows of its references), ``"hybrid"``
            (:class:`~flash_jax.search.HybridIndex`: both, and each shard
            calibrates its own layout choice), or an index class with
            ``build(packed, *, frame_size)`` and a ``ranked`` method.
          devices: the devices, in shard order (default: ``jax.devices()``).
            Without ``shard_sizes`` the shards have ``ceil(n_ref / D)``
            references (the last ones fewer) and a database smaller than the
            device count uses its first ``n_ref`` devices (no empty shard).
          shard_sizes: optional references per shard (one positive int per
            device, summing to ``n_ref``), e.g. for devices of unequal memory.
          index_options: keyword arguments for every shard's ``build`` (e.g.
            ``{"cost_model": model}`` for hybrid shards, which otherwise
            calibrate their own choice at their first search).
          concurrent: as the attribute.

        Raises:
          TypeError: non-uint32 input, an unknown index class, bad ``shard_sizes``,
            ``index_options`` that is not a dict, ``concurrent`` not None or
            a bool, shards without exact winners.
          ValueError: wrong shape, empty database, unknown ``layout`` name,
            empty or repeated ``devices``, ``shard_sizes`` of the wrong length
            or sum or with a size below 1, and what the layout's build raises.
        """
        builder, name = layout_builder(layout)
        if concurrent is not None:
            concurrent = check_flag("concurrent", concurrent)
        refs = check_database("packed_refs", packed_refs)
        devices = check_devices(devices)
        sizes = _shard_sizes(int(refs.shape[0]), len(devices), shard_sizes)
        if index_options is not None and not isinstance(index_options, Mapping):
            raise TypeError(
                "index_options must be a dict of keyword arguments for each shard's build, "
                f"got {type(index_options).__name__}"
            )
        options = dict(index_options or {})
        shards, offsets, lo = [], [], 0
        for size, dev in zip(sizes, devices, strict=False):
            with jax.default_device(dev):
                part = refs[lo : lo + size]
                shards.append(builder.build(part, frame_size=frame_size, **options))
            offsets.append(lo)
            lo += size
        return cls(
            shards=tuple(shards),
            offsets=tuple(offsets),
            n_refs=int(refs.shape[0]),
            frame_words=int(refs.shape[1]),
            frame_size=None if frame_size is None else (int(frame_size[0]), int(frame_size[1])),
            layout=name,
            devices=tuple(devices[: len(shards)]),
            concurrent=concurrent,
        )

    @property
    def n_words(self) -> int:
        return int(self.frame_words)

    def _checked(self, queries, k, rac):
        rac = check_flag("rac", rac)
        queries = np.asarray(check_packed("queries", queries))
        check_same_words(queries.shape[1], self.n_words, "the index has")
        return queries, check_top_k(k, self.n_refs), rac

    def ranked(self, queries, *, k: int, rac: bool):
        """Exact winners ``(s, m, idx)`` over all shards, int64 numpy ``(n_query, k)`` each.

        The contract of :mod:`flash_jax.search.index`, indices into the whole
        database.
        """
        queries, k, rac = self._checked(queries, k, rac)
        return self._merged(queries, k, rac)

    def _merged(self, queries, kk: int, rac: bool):
        concurrent = self.concurrent
        if concurrent is None:
            concurrent = self.devices is not None and len(set(self.devices)) > 1
        concurrent = concurrent and len(self.shards) > 1
        n_query = queries.shape[0]
        jobs = [(shard, min(kk, shard.n_refs)) for shard in self.shards]
        run = lambda job: job[0].ranked(queries, k=job[1], rac=rac)  # noqa: E731
        if concurrent:
            with ThreadPoolExecutor(max_workers=len(jobs)) as pool:
                lists = list(pool.map(run, jobs))
        else:
            lists = [run(job) for job in jobs]
        s = np.concatenate([lst[0] for lst in lists], axis=1)
        m = np.concatenate([lst[1] for lst in lists], axis=1)
        idx = np.concatenate([lst[2] + off for lst, off in zip(lists, self.offsets)], axis=1)
        best = [ranking.host_rank(s[q], m[q], idx[q], kk) for q in range(n_query)]
        return tuple(
            np.array([b[f] for b in best], np.int64).reshape(n_query, kk) for f in range(3)
        )

    def search(
        self, queries, *, k: int | None = None, rac: bool = True
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference(s) of every query over all shards (:mod:`flash_jax.search.index`).

        Identical results to one index over the whole database; indices into
        the whole database.
        """
        queries, kk, rac = self._checked(queries, k, rac)
        n_query = queries.shape[0]
        out_shape = (n_query,) if k is None else (n_query, kk)
        s, m, idx = self._merged(queries, kk, rac)
        q_pop = np.bitwise_count(queries).sum(axis=1, dtype=np.int64)
        score = ranking.host_scores(s, m, q_pop, rac=rac)
        return (
            jnp.asarray(idx.astype(np.int32).reshape(out_shape)),
            jnp.asarray(score.reshape(out_shape)),
        )
