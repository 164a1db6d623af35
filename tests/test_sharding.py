"""flash_jax.sharding: identical to the single-device kernel (and a Fraction reference).

The multi-device cases run in one subprocess with 4 forced CPU host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``), which must be set
before JAX starts; the in-process tests use the single CPU device (D = 1).
"""

import os
import subprocess
import sys
import textwrap
from fractions import Fraction
from pathlib import Path

import jax
import numpy as np
import pytest

from flash_jax.search import ShardedRefs, dense, flash_match, shard_refs, sharded_match

ROOT = Path(__file__).resolve().parents[1]


def fraction_top_k(queries, refs, *, rac, k):
    """Exact top-k indices by ``Fraction(S, M)``, ties -> lowest index (pure Python ints)."""
    out = []
    for q in queries:
        q_pop = sum(int(x).bit_count() for x in q)
        keys = []
        for i, r in enumerate(refs):
            s = sum((int(a) & int(b)).bit_count() for a, b in zip(q, r, strict=True))
            m = max(sum(int(x).bit_count() for x in r), q_pop, 1) if rac else 1
            keys.append((-Fraction(s, m), i))
        out.append([i for _, i in sorted(keys)[:k]])
    return np.asarray(out)


def sparse_words(rng, shape, ands=3):
    """Random uint32 words with bit density 2**-ands."""
    out = np.full(shape, 0xFFFFFFFF, np.uint32)
    for _ in range(ands):
        out &= rng.integers(0, 2**32, shape, dtype=np.uint32)
    return out


# ----------------------------------------------------------------------------- 4 devices

SCRIPT = textwrap.dedent(
    """
    import numpy as np, jax
    from flash_jax.search import flash_match
    from flash_jax.search import shard_refs, sharded_match
    from tests.test_sharding import fraction_top_k, sparse_words, tie_database

    assert len(jax.devices()) == 4, jax.devices()
    rng = np.random.default_rng(7)

    def same(a, b, what):
        for x, y, name in zip(a, b, ("indices", "scores")):
            x, y = np.asarray(x), np.asarray(y)
            assert x.dtype == y.dtype and x.shape == y.shape, (what, name, x.dtype, y.dtype)
            assert np.array_equal(x, y), (what, name, x, y)

    # 1001 references (not a multiple of 4: shards of 251, the last 248), 48-word
    # frames, exact ties across shard boundaries, an empty query; B = 20 (lanes).
    refs, queries, expect = tie_database(rng)
    sharded = shard_refs(refs)
    assert sharded.n_devices == 4 and sharded.shard_len == 251
    assert len(sharded.words.sharding.device_set) == 4
    for rac in (True, False):
        got = sharded_match(queries, sharded, rac=rac)
        same(got, flash_match(queries, refs, rac=rac), f"ties rac={rac}")
        if rac:
            assert np.array_equal(np.asarray(got[0])[: len(expect)], expect), got[0]
    got = sharded_match(queries, sharded, rac=True, top_k=3)
    same(got, flash_match(queries, refs, rac=True, top_k=3), "ties top_k=3")
    # 3 and 2 of the 4 devices; with 2, several query batches (the last one padded)
    want = flash_match(queries, refs)
    for n_dev, batch in ((3, 256), (2, 8)):
        sub = shard_refs(refs, devices=jax.devices()[:n_dev])
        assert sub.n_devices == n_dev
        same(sharded_match(queries, sub, query_batch=batch), want, f"D={n_dev}")

    # tiny databases: shards smaller than top_k, an empty shard (3 refs on 4
    # devices), B < 8 (references-in-lanes), vs flash_match and a Fraction reference.
    cases = ((10, True, None), (10, True, 10), (10, False, 10), (3, True, 3))
    for n_ref, rac, k in cases:
        rng = np.random.default_rng(n_ref)
        refs = sparse_words(rng, (n_ref, 3), ands=1)
        refs[n_ref - 1] = refs[0]  # a tie between the first and the last shard
        queries = sparse_words(rng, (5, 3), ands=1)
        queries[1] = refs[0]
        queries[2] = 0
        sharded = shard_refs(refs, ref_chunk=2)
        got = sharded_match(queries, sharded, rac=rac, top_k=k)
        same(got, flash_match(queries, refs, rac=rac, top_k=k), (n_ref, rac, k))
        exact = fraction_top_k(queries, refs, rac=rac, k=1 if k is None else k)
        idx = np.asarray(got[0]).reshape(len(queries), -1)
        assert np.array_equal(idx, exact), (n_ref, rac, k, idx, exact)

    # ShardedIndex wraps any layout: dense and transposed shards, one per device, merged
    # exactly (ties across shard boundaries, top-k, shards smaller than k)
    from flash_jax.search import ShardedIndex
    refs, queries, expect = tie_database(np.random.default_rng(7))
    for layout in ("dense", "transposed"):
        index = ShardedIndex.build(refs, layout=layout)
        assert len(index.shards) == 4 and index.offsets == (0, 251, 502, 753)
        devices = {next(iter(sh.blocks[0].devices())) for sh in index.shards}
        assert len(devices) == 4, (layout, devices)
        for rac in (True, False):
            same(index.search(queries, rac=rac), flash_match(queries, refs, rac=rac),
                 (layout, rac))
        same(index.search(queries, k=3), flash_match(queries, refs, top_k=3), (layout, 3))
        idx = np.asarray(index.search(queries[:4], k=2)[0])
        assert np.array_equal(idx, fraction_top_k(queries[:4], refs, rac=True, k=2)), idx
    small = sparse_words(np.random.default_rng(3), (6, 3), ands=1)  # shards of 2 < k = 5
    q = sparse_words(np.random.default_rng(4), (3, 3), ands=1)
    for layout in ("dense", "transposed"):
        got = ShardedIndex.build(small, layout=layout).search(q, k=5, rac=False)
        same(got, flash_match(q, small, top_k=5, rac=False), ("small", layout))

    # no queries at all
    empty = sharded_match(np.zeros((0, 3), np.uint32), sharded, top_k=2)
    assert empty[0].shape == (0, 2) and empty[0].dtype == np.int32
    assert empty[1].shape == (0, 2) and empty[1].dtype == np.float32
    print("SHARDING-OK")
    """
)


def tie_database(rng):
    """1001 sparse 48-word references with exact ties placed in different shards.

    Returns ``(refs, queries, expected)``: the first ``len(expected)`` queries
    have a known RAC winner (shards hold 251 references each on 4 devices).

    * query 0 equals references 10, 260 and 760 (shards 0, 1, 3): winner 10;
    * query 1 has ``2p`` active bits; reference 300 (shard 1) is it plus ``2p``
      more bits (``S / M = 2p / 4p``), reference 600 (shard 2) half of it
      (``p / 2p``): the same fraction, winner 300 (lowest index, not larger S);
    * query 2: the same pair with the indices swapped (half at 255, superset at
      700): winner 255;
    * query 3 is empty: index 0.
    """
    n_ref, n_words = 1001, 48
    refs = sparse_words(rng, (n_ref, n_words), ands=4)
    queries = sparse_words(rng, (20, n_words), ands=4)
    queries[0] = refs[10]
    refs[260] = refs[760] = refs[10]
    for qi, (superset, half) in ((1, (300, 600)), (2, (700, 255))):
        bits = np.zeros(n_words * 32, bool)
        bits[rng.choice(n_words * 32, 80, replace=False)] = True  # 2p = 80
        on = np.flatnonzero(bits)
        extra = rng.choice(np.flatnonzero(~bits), 80, replace=False)
        sup, hal = bits.copy(), np.zeros_like(bits)
        sup[extra] = True
        hal[on[:40]] = True
        queries[qi] = _pack(bits)
        refs[superset] = _pack(sup)
        refs[half] = _pack(hal)
    queries[3] = 0
    return refs, queries, np.array([10, 300, 255, 0])


def _pack(bits):
    """Bool ``(n_words * 32,)`` -> uint32 words, bit ``i`` of word ``w`` is pixel ``32 w + i``."""
    return (
        (bits.reshape(-1, 32).astype(np.uint64) << np.arange(32, dtype=np.uint64))
        .sum(axis=1, dtype=np.uint64)
        .astype(np.uint32)
    )


def test_four_devices_equal_one_device_exactly():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    run = subprocess.run(
        [sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert run.returncode == 0 and "SHARDING-OK" in run.stdout, run.stdout + run.stderr


# ----------------------------------------------------------------------------- one device


def test_tie_database_is_what_it_says():
    refs, queries, expect = tie_database(np.random.default_rng(7))
    popcount = lambda x: int(np.bitwise_count(x).sum())  # noqa: E731
    assert popcount(refs[300] & queries[1]) == 2 * popcount(refs[600] & queries[1]) == 80
    assert popcount(refs[300]) == 160 and popcount(refs[600]) == 40
    assert np.array_equal(refs[10], refs[760]) and np.array_equal(queries[0], refs[10])
    assert expect.tolist() == [10, 300, 255, 0]


@pytest.mark.parametrize("rac", [True, False], ids=["rac", "no-rac"])
def test_single_device_equals_flash_match_and_fractions(rac):
    rng = np.random.default_rng(3)
    refs = sparse_words(rng, (7, 3), ands=1)
    refs[5] = refs[1]
    queries = sparse_words(rng, (3, 3), ands=1)
    queries[0] = refs[1]
    queries[2] = 0
    sharded = shard_refs(refs, ref_chunk=2)
    assert isinstance(sharded, ShardedRefs) and sharded.n_devices == 1
    for k in (None, 7):
        got = sharded_match(queries, sharded, rac=rac, top_k=k)
        want = flash_match(queries, refs, rac=rac, top_k=k)
        for x, y in zip(got, want, strict=True):
            assert np.asarray(x).dtype == np.asarray(y).dtype
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        idx = np.asarray(got[0]).reshape(len(queries), -1)
        exact = fraction_top_k(queries, refs, rac=rac, k=idx.shape[1])
        np.testing.assert_array_equal(idx, exact)
    assert np.asarray(sharded_match(queries, sharded, rac=rac)[0])[2] == 0  # empty query
    # new data of the same shapes: no recompilation
    traces = dense._TRACE_COUNT["search"]
    other = shard_refs(sparse_words(rng, (7, 3), ands=1), ref_chunk=2)
    sharded_match(sparse_words(rng, (3, 3), ands=1), other, rac=rac)
    assert dense._TRACE_COUNT["search"] == traces


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda s: shard_refs(np.zeros((0, 3), np.uint32)), ValueError, "empty"),
        (lambda s: shard_refs(np.zeros((4, 3), np.int32)), TypeError, "uint32"),
        (lambda s: shard_refs(np.zeros((4, 3), np.uint32), devices=[]), ValueError, "devices"),
        (
            lambda s: shard_refs(np.zeros((4, 3), np.uint32), devices=jax.devices() * 2),
            ValueError,
            "distinct",
        ),
        (lambda s: shard_refs(np.zeros((4, 3), np.uint32), ref_chunk=3), ValueError, "power"),
        (lambda s: sharded_match(np.zeros((1, 4), np.uint32), s), ValueError, "4 words"),
        (lambda s: sharded_match(np.zeros((1, 3), np.uint32), s, top_k=5), ValueError, "exceeds"),
        (lambda s: sharded_match(np.zeros((1, 3), np.uint32), s, top_k=0), ValueError, "top_k"),
        (
            lambda s: sharded_match(np.zeros((1, 3), np.uint32), s, query_batch=0),
            ValueError,
            "query_batch",
        ),
        (lambda s: sharded_match(np.zeros((1, 3), np.uint32), "refs"), TypeError, "ShardedRefs"),
    ],
    ids=[
        "empty-db",
        "not-uint32",
        "no-devices",
        "repeated-devices",
        "bad-chunk",
        "word-mismatch",
        "top-k-too-large",
        "top-k-zero",
        "bad-batch",
        "not-sharded",
    ],
)
def test_validation(call, error, match):
    sharded = shard_refs(np.ones((4, 3), np.uint32))
    with pytest.raises(error, match=match):
        call(sharded)
