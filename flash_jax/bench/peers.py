"""The peers timed against each other: flash, numpy, FAISS, dense matmul."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..search import flash_match, prepare_refs
from .reference import numpy_match
from .workload import KEY_SHIFT, N_PIXELS, N_WORDS, popcounts

# --------------------------------------------------------------------------- peers


def _dense_match_impl(q_packed, r_dense, r_pop):
    shifts = jnp.arange(32, dtype=jnp.uint32)
    bits = (q_packed[:, :, None] >> shifts) & jnp.uint32(1)
    q_dense = bits.reshape(q_packed.shape[0], -1)[:, :N_PIXELS].astype(jnp.float32)
    s = (q_dense @ r_dense.T).astype(jnp.int32)  # exact: 0/1 inputs, sums <= 5,590
    q_pop = jnp.sum(bits, axis=(1, 2), dtype=jnp.int32)
    m = jnp.maximum(jnp.maximum(r_pop[None, :], q_pop[:, None]), 1)
    # floor(S * 2**26 / M) by long division in base 2**13 (int32 only)
    shift = jnp.int32(KEY_SHIFT)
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
