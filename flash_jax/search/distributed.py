"""Exact Flash search over a map split across processes and hosts (JAX multi-controller).

One database, ``P`` processes (one per host, GPU or core group), each holding
only a contiguous part of the references: process ``p`` holds references
``[offset_p, offset_p + n_p)`` (:func:`process_slice` splits ``n`` references
into ``ceil(n / P)``-sized parts; a file is read part by part with
``ReferenceDatabase.load(path, refs=slice(a, b))``, nothing else is copied).
The processes run the same program in lockstep (JAX's multi-controller model):

* :func:`initialize` joins the runtime (``jax.distributed.initialize``: its
  coordination service, gloo collectives on CPU, NCCL on GPU) from
  arguments, the environment (``JAX_COORDINATOR_ADDRESS``,
  ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``) or what JAX detects by itself
  (SLURM, Open MPI), with bounded waits;
* :meth:`DistributedIndex.build` (collective) builds the process's own index
  of any layout (``"dense"``, ``"transposed"``, ``"hybrid"`` or an index
  class) and checks that the parts of all processes tile ``[0, n)``;
* :meth:`DistributedIndex.search` / :meth:`~DistributedIndex.ranked`
  (collective, the same queries on every process) finds every process's
  exact ``k`` winners ``(S, M, global index)`` (``S = |Q AND R|``, ``M =
  max(|R|, |Q|, 1)`` with RAC, 1 without) with
  :meth:`~flash_jax.search.index.Index.ranked`, gathers them
  (``multihost_utils.process_allgather``) and merges the ``P`` ranked lists
  with :func:`flash_jax.search.ranking.merge_sorted` (exact integer
  comparison, ties to the lowest global index). The parts are contiguous, so
  the merge is the global ranking: indices and float32 scores (top-k
  included) equal one process's search of the whole database, bit for bit.
  Every process gets the full answer.

Conventions are those of :mod:`flash_jax.search`: ``indices[query]`` index
the whole database, scores higher is better, ties go to the lowest
reference index, an empty query gets index 0 and score 0.

Cost per query batch of ``n_q`` queries (``n_words`` words each, top ``k``):
each process searches ``n_p`` references (about ``1/P`` of the work); the
collectives move a 40-byte agreement header and ``12 * n_q' * k`` bytes of
winners per process (``n_q'`` = ``n_q`` rounded up to a power of two), which
every process receives from all ``P`` (an all-gather: ``12 P n_q' k`` bytes
in per process); the merge is ``k`` rounds over ``P`` heads per query
(``O(n_q k P)``). Queries are not moved: every process has them. Memory per
process: its part's layout (see the layout's docstring) plus ``12 P n_q' k``
bytes.

Failures. Every collective first gathers each process's argument checks
and a fingerprint of its arguments (query count, CRC-32 of the query bytes,
``k``, ``rac``), so a bad argument on one process, or processes that
disagree, raise everywhere together instead of a hang or a wrong answer.
A collective that loses a peer raises :class:`DistributedError`.
Bounded waits: a process that cannot reach the coordinator raises
:class:`DistributedError` after ``timeout_s``; a process that dies is
noticed by the others within ``timeout_s`` (the runtime's heartbeat): either
their collective fails (:class:`DistributedError`) or JAX's coordination
service terminates them with the log line "Terminating process because the
JAX distributed service detected fatal errors" (a fatal error of the
runtime, which Python cannot catch). :func:`launch_local` starts ``P``
local processes and stops all of them as soon as one fails.

What is tested (CPU, gloo): 2 and 3 local processes against one process's
search of the whole database (dense and transposed parts, uneven and empty
parts, ties across process boundaries, top-k, RAC on and off, empty query
batches), a killed process and an unreachable coordinator. GPUs (NCCL) and
several hosts use the same code path but are not tested here.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import tempfile
import time
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import ranking
from .checks import (
    check_flag,
    check_packed,
    check_padding,
    check_positive,
    check_same_words,
    check_top_k,
    frame_pixels,
    next_pow2,
)
from .sharded import layout_builder

__all__ = [
    "DEFAULT_TIMEOUT_S",
    "ENV_COORDINATOR",
    "ENV_NUM_PROCESSES",
    "ENV_PROCESS_ID",
    "DistributedError",
    "DistributedIndex",
    "LaunchResult",
    "free_port",
    "initialize",
    "launch_local",
    "process_slice",
]

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"  #: ``host:port`` of process 0's coordinator
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"  #: number of processes
ENV_PROCESS_ID = "JAX_PROCESS_ID"  #: this process's rank, ``0 .. P - 1``
DEFAULT_TIMEOUT_S = 60  #: bound on joining the runtime and on noticing a dead process


class DistributedError(ConnectionError):
    """The distributed runtime failed: a peer died, is unreachable, or the runtime refused."""


# --------------------------------------------------------------------------- the runtime


def _env_int(name: str) -> int | None:
    text = os.environ.get(name)
    if text is None or not text.strip():
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"environment variable {name}={text!r} is not an integer") from None


def _split_address(address: str) -> tuple[str, int]:
    host, sep, port = str(address).rpartition(":")
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not sep or not host or not 1 <= number <= 65535:
        raise ValueError(
            f"coordinator address {address!r} must be HOST:PORT (e.g. node0:1234), "
            "the host of process 0 and a free port"
        )
    return host.strip("[]"), number


def _check_coordinator_host(host: str, port: int) -> None:
    """Process 0 runs the coordinator: its host must be this machine and the port free."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as err:
        raise DistributedError(f"cannot resolve the coordinator host {host!r}: {err}") from None
    for family, kind, proto, _, addr in infos:
        with socket.socket(family, kind, proto) as s:
            try:
                s.bind((addr[0], 0))
            except OSError:
                continue
        return
    raise DistributedError(
        f"process 0 runs the coordinator, but {host!r} is not an address of this machine: "
        "start process 0 on the coordinator's host, or fix the address"
    )


def _wait_for_coordinator(host: str, port: int, timeout_s: float, process_id: int) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=min(2.0, timeout_s)):
                return
        except OSError as err:
            if time.monotonic() >= deadline:
                raise DistributedError(
                    f"process {process_id}: cannot reach the coordinator at {host}:{port} within "
                    f"{timeout_s:g} s ({err}); is process 0 running there, and is the address "
                    "right?"
                ) from None
            time.sleep(0.2)


def initialize(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> tuple[int, int]:
    """Join JAX's distributed runtime, with bounded waits; call before any other JAX work.

    Arguments left None come from the environment (:data:`ENV_COORDINATOR`,
    :data:`ENV_NUM_PROCESSES`, :data:`ENV_PROCESS_ID`); with none of them
    set anywhere, ``jax.distributed.initialize()`` detects the cluster
    itself (SLURM, Open MPI, Cloud TPU). Before joining, process 0 checks
    that the coordinator's host is this machine and every other process
    waits (at most ``timeout_s``) until the coordinator accepts connections,
    so a wrong address is a clear error, not a hang. Already joined: returns
    at once.

    Args:
      coordinator_address: ``host:port`` of process 0 (it runs the coordinator).
      num_processes: ``P >= 1``.
      process_id: this process's rank, ``0 <= process_id < P``.
      timeout_s: bound on joining, and JAX's heartbeat and shutdown timeouts
        (a dead peer is noticed within it).

    Returns:
      ``(process_index, process_count)``.

    Raises:
      ValueError: malformed address or environment values, a rank outside
        ``[0, P)``, no cluster found.
      DistributedError: the coordinator cannot be reached (or, on process 0,
        is not this machine), or the runtime refuses to start.
    """
    if jax.distributed.is_initialized():
        return jax.process_index(), jax.process_count()
    timeout_s = float(timeout_s)
    if not timeout_s > 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
    address = coordinator_address or os.environ.get(ENV_COORDINATOR) or None
    n = num_processes if num_processes is not None else _env_int(ENV_NUM_PROCESSES)
    rank = process_id if process_id is not None else _env_int(ENV_PROCESS_ID)
    waits = {
        "initialization_timeout": max(1, int(timeout_s)),
        "heartbeat_timeout_seconds": max(1, int(timeout_s)),
        "shutdown_timeout_seconds": max(1, int(timeout_s)),
    }
    if address is None and n is None and rank is None:
        try:
            jax.distributed.initialize(**waits)  # SLURM, Open MPI, ... detected by JAX
        except ValueError as err:
            raise ValueError(
                f"no distributed environment found ({err}): set {ENV_COORDINATOR}, "
                f"{ENV_NUM_PROCESSES} and {ENV_PROCESS_ID}, or run under SLURM or Open MPI"
            ) from None
        except RuntimeError as err:
            raise DistributedError(f"the JAX distributed runtime did not start: {err}") from None
        return jax.process_index(), jax.process_count()
    given = ((ENV_COORDINATOR, address), (ENV_NUM_PROCESSES, n), (ENV_PROCESS_ID, rank))
    missing = [name for name, value in given if value is None]
    if missing:
        raise ValueError(f"a distributed run needs {', '.join(missing)} as well")
    n = check_positive("num_processes", n)
    if isinstance(rank, bool) or not isinstance(rank, int | np.integer) or not 0 <= rank < n:
        raise ValueError(f"process_id must be an int in [0, {n}), got {rank!r}")
    host, port = _split_address(address)
    if rank == 0:
        _check_coordinator_host(host, port)
    else:
        _wait_for_coordinator(host, port, timeout_s, int(rank))
    try:
        jax.distributed.initialize(
            coordinator_address=f"{host}:{port}" if ":" not in host else f"[{host}]:{port}",
            num_processes=int(n),
            process_id=int(rank),
            **waits,
        )
    except (RuntimeError, ValueError) as err:
        raise DistributedError(
            f"process {rank}: the JAX distributed runtime did not start: {err}"
        ) from None
    return jax.process_index(), jax.process_count()


def process_slice(n_refs: int, *, process_id: int | None = None, n_processes: int | None = None):
    """This process's contiguous part of ``n_refs`` references: ``slice(a, b)``.

    Parts of ``ceil(n_refs / P)`` references in rank order (the last ones
    smaller, possibly empty when ``n_refs < P``); the defaults are
    ``jax.process_index()`` and ``jax.process_count()``. Pass the result to
    ``ReferenceDatabase.load(path, refs=...)``.

    Raises:
      ValueError: negative ``n_refs``, ``n_processes < 1``, ``process_id``
        outside ``[0, n_processes)``.
    """
    if isinstance(n_refs, bool) or not isinstance(n_refs, int | np.integer) or n_refs < 0:
        raise ValueError(f"n_refs must be an int >= 0, got {n_refs!r}")
    p = jax.process_count() if n_processes is None else check_positive("n_processes", n_processes)
    rank = jax.process_index() if process_id is None else process_id
    if isinstance(rank, bool) or not isinstance(rank, int | np.integer) or not 0 <= rank < p:
        raise ValueError(f"process_id must be an int in [0, {p}), got {rank!r}")
    size = -(-int(n_refs) // p)
    start = min(int(rank) * size, int(n_refs))
    return slice(start, min(start + size, int(n_refs)))


def _gather(block: np.ndarray, what: str) -> np.ndarray:
    """int32 ``block`` of every process, stacked in rank order: ``(P, *block.shape)``."""
    if jax.process_count() == 1:
        return block[None]
    from jax.experimental import multihost_utils

    try:
        out = multihost_utils.process_allgather(block, tiled=False)
    except (RuntimeError, ValueError) as err:
        raise DistributedError(
            f"process {jax.process_index()}: the gather of {what} across "
            f"{jax.process_count()} processes failed (a process died or lost its "
            f"connection?): {' '.join(str(err).split())}"
        ) from None
    return np.asarray(out).astype(np.int32, copy=False)


def _gather_ints(values, what: str) -> np.ndarray:
    """Non-negative ints (< 2**62) of every process: int64 ``(P, len(values))``."""
    values = np.asarray([int(v) for v in values], np.int64)
    halves = np.stack([values >> 31, values & 0x7FFFFFFF]).astype(np.int32)
    got = _gather(halves, what)
    return got[:, 0].astype(np.int64) << 31 | got[:, 1].astype(np.int64)


def _together(
    what: str, error: BaseException | None, fields: dict[str, int], *, same: bool = True
) -> np.ndarray:
    """The step every collective starts with: the processes' argument checks and fields.

    Each process checks its own arguments first and passes the ``error``
    (None: fine) and its ``fields`` (non-negative ints; with ``same``, they
    must be equal on every process). They are gathered, so every process
    raises together: its own error, or, when only others failed or the
    fields differ, a ValueError naming them (never a process left waiting in
    a collective the others never join).

    Returns:
      The gathered fields, int64 ``(P, len(fields))``.
    """
    names = list(fields)
    values = [0 if error is None else 1] + [0 if error else int(fields[k]) for k in names]
    # (``fields`` has the same keys on every process, so the gathered shapes match)
    every = _gather_ints(values, what)
    if error is not None:
        raise error
    failed = np.flatnonzero(every[:, 0]).tolist()
    if failed:
        raise ValueError(
            f"{what}: process(es) {failed} failed (their error says why); every process "
            "must make the same call with the same arguments"
        )
    for j, name in enumerate(names if same else [], 1):
        if np.any(every[:, j] != every[0, j]):
            per = ", ".join(f"process {p}: {int(v)}" for p, v in enumerate(every[:, j]))
            raise ValueError(
                f"{what}: the processes disagree on {name} ({per}); every process must make "
                "the same call with the same arguments"
            )
    return every[:, 1:]


def _fingerprint(arr: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(arr).view(np.uint8).tobytes()) & 0x7FFFFFFF


# --------------------------------------------------------------------------- the index


@dataclass(frozen=True)
class DistributedIndex:
    """One database over several processes: this process's part and the map of all parts.

    Build it on every process with :meth:`build` (from packed rows) or
    :meth:`from_index` (from an index already built); then every process
    calls :meth:`search` with the same queries and gets the same answer.

    Attributes:
      local: this process's index (None when its part is empty).
      offsets: global index of every process's first reference, rank order.
      sizes: references of every process's part.
      n_refs: references in the whole database.
      frame_words: words per packed frame.
      frame_size: ``(width, height)`` when known (same on every process).
      process_index: this process's rank.
    """

    local: object
    offsets: tuple[int, ...]
    sizes: tuple[int, ...]
    n_refs: int
    frame_words: int
    frame_size: tuple[int, int] | None
    process_index: int

    @property
    def n_words(self) -> int:
        return int(self.frame_words)

    @property
    def offset(self) -> int:
        """Global index of this process's first reference."""
        return int(self.offsets[self.process_index])

    @property
    def n_local(self) -> int:
        """References of this process's part."""
        return int(self.sizes[self.process_index])

    @property
    def n_processes(self) -> int:
        return len(self.sizes)

    @classmethod
    def build(
        cls,
        packed_refs,
        *,
        offset: int,
        frame_size=None,
        layout="dense",
        index_options: Mapping | None = None,
    ) -> DistributedIndex:
        """Build this process's index from its rows (collective: every process calls it).

        Args:
          packed_refs: uint32 ``(n_p, n_words)``, references ``[offset,
            offset + n_p)`` of the whole database (``n_p = 0`` allowed).
          offset: global index of the first row (``db.ref_offset`` of a
            partial load).
          frame_size: optional ``(width, height)`` (checked as by the layout).
          layout: ``"dense"``, ``"transposed"``, ``"hybrid"`` or an index class
            with ``build(packed, *, frame_size, **index_options)`` whose indexes
            :meth:`~flash_jax.search.index.Index.ranked` accepts.
          index_options: keyword arguments for the layout's ``build``.

        Raises:
          TypeError: non-uint32 rows, an unknown layout class, options not a dict.
          ValueError: bad shapes or layout name, a negative offset, parts of
            the processes that do not tile ``[0, n)`` or differ in word count,
            frame size or layout (raised on every process), an empty database.
          DistributedError: a peer was lost.
        """
        local, n, words, kind, error = None, 0, 0, "none", None
        try:  # a failure here is raised on every process, together (see _together)
            builder, _ = layout_builder(layout)
            if index_options is not None and not isinstance(index_options, Mapping):
                raise TypeError(f"index_options must be a dict, got {type(index_options).__name__}")
            refs = check_packed("packed_refs", packed_refs)
            if frame_size is not None:
                frame_pixels(frame_size, refs.shape[1], name="packed_refs")
            n, words, kind = int(refs.shape[0]), int(refs.shape[1]), builder.__name__
            if n:
                local = builder.build(refs, frame_size=frame_size, **dict(index_options or {}))
        except Exception as err:  # noqa: BLE001 (re-raised after the gather)
            error = err
        return cls._assemble(local, n, words, offset, frame_size, kind, error=error)

    @classmethod
    def from_index(cls, local, *, offset: int, frame_size=None) -> DistributedIndex:
        """Wrap this process's built index (collective); ``local`` None for an empty part.

        ``local`` has ``n_refs``, ``n_words`` and is accepted by
        :meth:`~flash_jax.search.index.Index.ranked`; with ``local`` None
        the word count comes from the other processes. Raises as :meth:`build`.
        """
        n = 0 if local is None else int(local.n_refs)
        words = 0 if local is None else int(local.n_words)
        if frame_size is None and local is not None:
            frame_size = getattr(local, "frame_size", None)
        kind = "none" if local is None else type(local).__name__
        return cls._assemble(local, n, words, offset, frame_size, kind, error=None)

    @classmethod
    def from_database(cls, part, *, layout="dense", index_options=None) -> DistributedIndex:
        """:meth:`build` from a (partial) :class:`~flash_jax.ReferenceDatabase`: its
        ``packed`` rows at its ``ref_offset``, with its frame size."""
        return cls.build(
            part.packed,
            offset=part.ref_offset,
            frame_size=part.config.frame_size,
            layout=layout,
            index_options=index_options,
        )

    @classmethod
    def _assemble(cls, local, n_local, n_words, offset, frame_size, kind, *, error):
        w = h = 0
        if error is None:
            try:
                if isinstance(offset, bool) or not isinstance(offset, int | np.integer):
                    raise ValueError(f"offset must be an int >= 0, got {offset!r}")
                if offset < 0:
                    raise ValueError(f"offset must be an int >= 0, got {offset!r}")
                if frame_size is not None:
                    w, h = (check_positive("frame width", frame_size[0]),
                            check_positive("frame height", frame_size[1]))  # fmt: skip
            except (TypeError, ValueError) as err:
                error = err
        fields = {
            "offset": 0 if error else int(offset),
            "size": n_local,
            "words": n_words,
            "width": w,
            "height": h,
            "layout": zlib.crc32(kind.encode()) & 0x7FFFFFFF,
        }
        every = _together("building the parts of the database", error, fields, same=False)
        offsets, sizes = every[:, 0], every[:, 1]
        where = ", ".join(f"[{int(a)}, {int(a + b)})" for a, b in zip(offsets, sizes, strict=True))
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        if not np.array_equal(offsets, starts):
            raise ValueError(
                f"the processes' parts {where} do not tile the database in rank order "
                "(process p must hold the rows right after process p - 1's)"
            )
        n_refs = int(sizes.sum())
        if n_refs == 0:
            raise ValueError("the reference database is empty (every process's part is empty)")
        held = every[sizes > 0]
        for j, name in ((2, "words per frame"), (3, "frame size"), (4, "frame size"),
                        (5, "layout")):  # fmt: skip
            if np.any(held[:, j] != held[0, j]):
                raise ValueError(f"the processes' parts {where} differ in {name}")
        size = None if held[0, 3] == 0 else (int(held[0, 3]), int(held[0, 4]))
        return cls(
            local=local,
            offsets=tuple(int(x) for x in offsets),
            sizes=tuple(int(x) for x in sizes),
            n_refs=n_refs,
            frame_words=int(held[0, 2]),
            frame_size=size,
            process_index=jax.process_index(),
        )

    # ------------------------------------------------------------------ searching

    def _start_search(self, queries, k, rac):
        """The checked ``(queries, k, rac)`` of a search, agreed by every process."""
        names = ("query count", "query bytes (CRC-32)", "k", "rac")
        error, fields = None, dict.fromkeys(names, 0)  # the same keys on every process
        try:
            rac = check_flag("rac", rac)
            queries = np.asarray(check_packed("queries", queries))
            check_same_words(queries.shape[1], self.n_words, "the index has")
            size = self.frame_size
            if size is not None:
                n_pixels = frame_pixels(size, queries.shape[1], name="queries")
                check_padding("queries", queries, n_pixels, size)
            k = check_top_k(k, self.n_refs, name="k")
            values = (queries.shape[0], _fingerprint(queries), k, int(rac))
            fields = dict(zip(names, values, strict=True))
        except (TypeError, ValueError) as err:
            error = err
        _together("a distributed search", error, fields)
        return queries, k, rac

    def ranked(self, queries, *, k: int, rac: bool = True):
        """Exact global winners ``(s, m, idx)``: int64 numpy ``(n_query, k)`` (collective).

        The triples of :meth:`~flash_jax.search.index.Index.ranked` over
        the whole database (``idx`` global), the same on every process.
        Raises as :meth:`search`.
        """
        queries, kk, rac = self._start_search(queries, k, rac, None)
        return self._ranked(queries, kk, rac)

    def _ranked(self, queries, kk: int, rac: bool):
        n_query = int(queries.shape[0])
        if n_query == 0:
            empty = np.zeros((0, kk), np.int64)
            return empty, empty.copy(), empty.copy()
        rows = next_pow2(n_query)  # bounded set of gather/merge shapes
        block = np.empty((3, rows, kk), np.int32)
        block[0], block[1], block[2] = -1, 1, ranking.INVALID_INDEX  # "no candidate"
        if self.local is not None:
            k_local = min(kk, self.n_local)
            s, m, i = self.local.ranked(queries, k=k_local, rac=rac)
            block[0, :n_query, :k_local] = s
            block[1, :n_query, :k_local] = m
            block[2, :n_query, :k_local] = i + self.offset
        lists = _gather(block, "the winners")  # (P, 3, rows, k)
        wide = ranking.needs_wide(self.n_words * 32)
        merged = ranking.merge_sorted_jit(
            tuple(jnp.asarray(lists[:, f]) for f in range(3)), kk, wide=wide
        )
        return tuple(np.asarray(x)[:n_query].astype(np.int64) for x in merged)

    def search(
        self, queries, *, k: int | None = None, rac: bool = True
    ) -> tuple[jax.Array, jax.Array]:
        """Best reference(s) of every query over the whole database (collective).

        Every process passes the same queries, ``k`` and ``rac``: their
        checks and a fingerprint of them are gathered first, so a bad or
        differing argument raises on every process together.

        Args:
          queries: uint32 ``(n_query, n_words)`` packed query frames.
          k: None for the best match, or the ``k`` best in rank order.
          rac: Reference Activity Compensation (default True).

        Returns:
          ``(indices, scores)``: int32 and float32 ``(n_query,)`` (or
          ``(n_query, k)``), global indices, identical to one index over the
          whole database.

        Raises:
          TypeError: non-uint32 queries, non-bool ``rac``, non-int ``k``.
          ValueError: bad shapes, ``k`` above the database size, padding
            bits set, processes that disagree (or whose
            arguments failed these checks).
          DistributedError: a peer was lost during the search.
        """
        queries, kk, rac = self._start_search(queries, k, rac)
        s, m, idx = self._ranked(queries, kk, rac)
        q_pop = np.bitwise_count(queries).sum(axis=1, dtype=np.int64)
        score = ranking.host_scores(s, m, q_pop, rac=rac)
        shape = (queries.shape[0],) if k is None else (queries.shape[0], kk)
        return jnp.asarray(idx.astype(np.int32).reshape(shape)), jnp.asarray(score.reshape(shape))

    def take(self, values, indices) -> np.ndarray:
        """``values_of_whole_database[indices]`` from every process's rows (collective).

        For the fields beside the frames (window times, positions) of
        winners held by other processes: ``values`` are this process's rows
        (``(n_local, ...)``, row ``j`` = reference ``offset + j``; any
        fixed-size dtype, the same on every process), ``indices`` global
        (the same on every process). The bytes are moved as they are, so
        float64 values come back exact.

        Raises:
          ValueError: ``values`` with another row count, indices outside
            ``[0, n_refs)``, processes that disagree.
        """
        names = ("index count", "indices (CRC-32)", "row bytes")
        error, fields = None, dict.fromkeys(names, 0)  # the same keys on every process
        try:
            values = np.asarray(values)
            idx = np.asarray(indices).reshape(-1)
            if idx.size and not np.issubdtype(idx.dtype, np.integer):
                raise TypeError(f"indices must be integers, got dtype {idx.dtype}")
            idx = idx.astype(np.int64)
            if values.ndim == 0 or values.shape[0] != self.n_local:
                raise ValueError(f"values must have this process's {self.n_local} rows, "
                                 f"got shape {values.shape}")  # fmt: skip
            if idx.size and (idx.min() < 0 or idx.max() >= self.n_refs):
                raise ValueError(
                    f"indices must be in [0, {self.n_refs}), got {idx.min()}..{idx.max()}"
                )
            row_bytes = values.dtype.itemsize * int(np.prod(values.shape[1:], dtype=np.int64))
            fields = dict(zip(names, (idx.size, _fingerprint(idx), row_bytes), strict=True))
        except (TypeError, ValueError) as err:
            error = err
        _together("a distributed take", error, fields)
        out = np.zeros((idx.size, *values.shape[1:]), values.dtype)
        mine = (idx >= self.offset) & (idx < self.offset + self.n_local)
        out[mine] = values[idx[mine] - self.offset]
        raw = out.reshape(idx.size, -1).view(np.uint8).reshape(idx.size, row_bytes)
        words = -(-row_bytes // 4)
        padded = np.zeros((next_pow2(max(idx.size, 1)), words * 4), np.uint8)
        padded[: idx.size, :row_bytes] = raw
        every = _gather(padded.view(np.int32), "the looked-up rows")  # (P, rows, words)
        owner = np.searchsorted(np.asarray(self.offsets), idx, side="right") - 1
        picked = every[owner, np.arange(idx.size)].view(np.uint8)[:, :row_bytes]
        return np.ascontiguousarray(picked).view(values.dtype).reshape(out.shape)


# --------------------------------------------------------------------------- local launch


def free_port() -> int:
    """A TCP port free on this machine now (for a local coordinator)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class LaunchResult:
    """What :func:`launch_local` saw.

    Attributes:
      returncodes: every process's exit status (negative: killed by that
        signal; processes stopped because another failed are included).
      stderr: every process's standard error (text).
      stdout: every process's standard output (text; empty strings unless
        captured).
      failed: rank of the first process seen failing (None: all succeeded).
      timed_out: the whole run passed ``timeout_s`` and was stopped.
    """

    returncodes: tuple[int, ...]
    stderr: tuple[str, ...]
    failed: int | None
    timed_out: bool = False
    stdout: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.failed is None and not self.timed_out


def launch_local(
    command: Sequence[str],
    n_processes: int,
    *,
    env: Mapping[str, str] | None = None,
    timeout_s: float | None = None,
    grace_s: float = 5.0,
    capture_stdout: bool = False,
) -> LaunchResult:
    """Run ``command`` as ``n_processes`` local processes of one distributed run.

    Each copy gets :data:`ENV_COORDINATOR` (``127.0.0.1`` and a free port),
    :data:`ENV_NUM_PROCESSES` and :data:`ENV_PROCESS_ID` in its environment
    (plus ``env``), so :func:`initialize` joins them; standard error is
    captured, standard output inherited or captured (``capture_stdout``).
    As soon as one process exits with a non-zero status, or ``timeout_s``
    passes, the others are sent SIGTERM and, ``grace_s`` later, SIGKILL: the
    call never waits on a run that has already failed.

    Args:
      command: the program and its arguments (e.g. ``[sys.executable, "job.py"]``).
      n_processes: ``P >= 1``.
      env: extra environment variables.
      timeout_s: bound on the whole run (None: none).
      grace_s: seconds between SIGTERM and SIGKILL.

    Returns:
      A :class:`LaunchResult`.
    """
    n = check_positive("n_processes", n_processes)
    command = [str(c) for c in command]
    if not command:
        raise ValueError("command is empty")
    base = {**os.environ, **dict(env or {})}
    base[ENV_COORDINATOR] = f"127.0.0.1:{free_port()}"
    base[ENV_NUM_PROCESSES] = str(n)
    start = time.monotonic()
    with contextlib.ExitStack() as stack:
        logs = [stack.enter_context(tempfile.TemporaryFile("w+")) for _ in range(n)]
        outs = [
            stack.enter_context(tempfile.TemporaryFile("w+")) if capture_stdout else None
            for _ in range(n)
        ]
        procs = []
        try:
            for rank in range(n):
                child = {**base, ENV_PROCESS_ID: str(rank)}
                out, err = outs[rank], logs[rank]
                procs.append(subprocess.Popen(command, env=child, stdout=out, stderr=err))
            failed, timed_out = None, False
            while failed is None and any(p.poll() is None for p in procs):
                for rank, p in enumerate(procs):
                    if p.poll() not in (None, 0):
                        failed = rank
                        break
                if timeout_s is not None and time.monotonic() - start > timeout_s:
                    timed_out = True
                    break
                time.sleep(0.05)
            if failed is None and not timed_out:
                bad = [r for r, p in enumerate(procs) if p.returncode != 0]
                failed = bad[0] if bad else None
        finally:
            _stop(procs, grace_s)
        codes = tuple(int(p.returncode) for p in procs)
        texts = {}
        for name, files in (("stderr", logs), ("stdout", outs)):
            texts[name] = []
            for log in files:
                if log is not None:
                    log.seek(0)
                texts[name].append("" if log is None else log.read())
    return LaunchResult(
        returncodes=codes,
        stderr=tuple(texts["stderr"]),
        stdout=tuple(texts["stdout"]),
        failed=failed,
        timed_out=timed_out,
    )


def _stop(procs, grace_s: float) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
