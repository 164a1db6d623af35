"""flash_jax.sharding: identical to the single-device kernel (and a Fraction reference).

The multi-device cases run in one subprocess with 4 forced CPU host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``), which must be set
before JAX starts; the in-process tests use the single CPU device (D = 1).
"""

import dataclasses
import os
import subprocess
import sys
import textwrap
from fractions import Fraction
from pathlib import Path

import jax
import numpy as np
import pytest
from reference import reference_match

from flash_jax.search import (
    ShardedIndex,
    ShardedRefs,
    check_query_frame_size,
    dense,
    flash_match,
    shard_refs,
    sharded_match,
)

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
    got = sharded_match(queries, sharded, rac=True, k=3)
    same(got, flash_match(queries, refs, rac=True, k=3), "ties k=3")
    # 3 and 2 of the 4 devices; with 2, several query batches (the last one padded)
    want = flash_match(queries, refs)
    for n_dev, batch in ((3, 256), (2, 8)):
        sub = shard_refs(refs, devices=jax.devices()[:n_dev])
        assert sub.n_devices == n_dev
        same(sharded_match(queries, sub, query_batch=batch), want, f"D={n_dev}")

    # tiny databases: shards smaller than k, an empty shard (3 refs on 4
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
        got = sharded_match(queries, sharded, rac=rac, k=k)
        same(got, flash_match(queries, refs, rac=rac, k=k), (n_ref, rac, k))
        exact = fraction_top_k(queries, refs, rac=rac, k=1 if k is None else k)
        idx = np.asarray(got[0]).reshape(len(queries), -1)
        assert np.array_equal(idx, exact), (n_ref, rac, k, idx, exact)

    # no queries at all
    empty = sharded_match(np.zeros((0, 3), np.uint32), sharded, k=2)
    assert empty[0].shape == (0, 2) and empty[0].dtype == np.int32
    assert empty[1].shape == (0, 2) and empty[1].dtype == np.float32
    print("SHARDING-OK")
    """
)


INDEX_SCRIPT = textwrap.dedent(
    """
    import dataclasses, threading
    import numpy as np, jax
    from flash_jax.search import HybridIndex, ShardedIndex, TransposedIndex
    from tests.test_sharding import arrays_of, expected, sparse_words, tie_database

    assert len(jax.devices()) == 4, jax.devices()

    def same(got, refs, queries, *, rac=True, k=None, what=""):
        want = expected(queries, refs, rac=rac, k=k)
        for x, y, name in zip(got, want, ("indices", "scores")):
            x = np.asarray(x)
            assert x.dtype == y.dtype and x.shape == y.shape, (what, name, x.dtype, x.shape)
            assert np.array_equal(x, y), (what, name, x, y)

    # 1001 references on 4 devices (shards of 251, the last 248), ties across shard
    # boundaries, an empty query; every layout, each shard's arrays on its own device
    refs, queries, expect = tie_database(np.random.default_rng(7))
    queries = queries[:6]
    # one measured cost model for every hybrid shard (calibrating is a dozen searches)
    model = {"cost_model": HybridIndex.build(refs[:251]).model()}
    for layout in ("dense", "transposed", "hybrid"):
        options = model if layout == "hybrid" else None
        index = ShardedIndex.build(refs, layout=layout, index_options=options)
        assert index.offsets == (0, 251, 502, 753) and index.layout == layout
        assert [s.n_refs for s in index.shards] == [251, 251, 251, 248]
        for shard, dev in zip(index.shards, index.devices):
            assert {d for a in arrays_of(shard) for d in a.devices()} == {dev}, (layout, dev)
        assert len(set(index.devices)) == 4
        for rac, k in ((True, None), (False, None), (True, 3)):
            same(index.search(queries, rac=rac, k=k), refs, queries, rac=rac, k=k,
                 what=(layout, rac, k))
        got = index.search(queries[:4])
        assert np.asarray(got[0]).tolist() == expect.tolist(), got
    serial = dataclasses.replace(index, concurrent=False).search(queries, k=3)
    same(serial, refs, queries, k=3, what=(layout, "serial"))

    # uneven shards given explicitly (one of a single reference), ties across them, top-k
    # across shards; the 3 references past index 251 repeat references 0..2
    refs2 = refs.copy()
    refs2[251:254] = refs2[0:3]
    q2 = np.concatenate([refs2[:3], queries[4:6]])
    for layout in ("transposed", "hybrid"):  # hybrid top-k runs dense
        options = model if layout == "hybrid" else None
        index = ShardedIndex.build(
            refs2, layout=layout, shard_sizes=(1, 250, 3, 747), index_options=options
        )
        assert index.offsets == (0, 1, 251, 254)
        for k in (None, 4):
            same(index.search(q2, k=k), refs2, q2, k=k, what=("uneven", layout, k))

    # shards smaller than k, and more devices than references (3 refs: 3 shards)
    small = sparse_words(np.random.default_rng(3), (6, 3), ands=1)  # shards of 2 < k = 5
    q = sparse_words(np.random.default_rng(4), (3, 3), ands=1)
    tiny = small[:3]
    for layout in ("transposed", "hybrid"):
        options = model if layout == "hybrid" else None
        got = ShardedIndex.build(small, layout=layout, index_options=options).search(
            q, k=5, rac=False
        )
        same(got, small, q, rac=False, k=5, what=("small", layout))
        index = ShardedIndex.build(tiny, layout=layout, index_options=options)
        assert len(index.shards) == 3 and index.offsets == (0, 1, 2)
        same(index.search(q, k=3), tiny, q, k=3, what=("tiny", layout))

    # any index class with build and ranked; the 4 shards are searched at the same time
    # (a barrier of 4 breaks unless all of them are in ranked together), and in turn
    # from this thread with concurrent=False
    barrier, threads = threading.Barrier(4, timeout=30), set()

    class Recording:
        def __init__(self, inner):
            self.inner, self.n_refs = inner, inner.n_refs

        @classmethod
        def build(cls, packed, *, frame_size=None):
            return cls(TransposedIndex.build(packed, frame_size=frame_size))

        def ranked(self, queries, *, k, rac):
            threads.add(threading.get_ident())
            if barrier is not None:
                barrier.wait()
            return self.inner.ranked(queries, k=k, rac=rac)

    index = ShardedIndex.build(refs, layout=Recording)
    assert index.layout == "Recording"
    same(index.search(queries, k=2), refs, queries, k=2, what="class")
    assert threading.get_ident() not in threads and len(threads) == 4, threads
    barrier, threads = None, set()
    serial = dataclasses.replace(index, concurrent=False)
    same(serial.search(queries), refs, queries, what="class serial")
    assert threads == {threading.get_ident()}, threads
    print("SHARDED-INDEX-OK")
    """
)


def arrays_of(obj):
    """Every ``jax.Array`` inside an index (dataclasses, tuples), for device checks."""
    if isinstance(obj, jax.Array):
        return [obj]
    if dataclasses.is_dataclass(obj):
        return [a for f in dataclasses.fields(obj) for a in arrays_of(getattr(obj, f.name))]
    if isinstance(obj, tuple | list):
        return [a for x in obj for a in arrays_of(x)]
    return []


def expected(queries, refs, *, rac, k=None):
    """``(indices int32, scores float32)`` of the rational reference, shaped as ``search``."""
    idx, s, m, q_pop = reference_match(queries, refs, rac=rac, k=1 if k is None else k)
    score = s.astype(np.float32)
    if rac:
        score = q_pop.astype(np.float32)[:, None] * score / m.astype(np.float32)
    if k is None:
        idx, score = idx[:, 0], score[:, 0]
    return idx.astype(np.int32), score.astype(np.float32)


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


def _run_on_four_devices(script: str):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "tests"), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True
    )


def test_four_devices_equal_one_device_exactly():
    run = _run_on_four_devices(SCRIPT)
    assert run.returncode == 0 and "SHARDING-OK" in run.stdout, run.stdout + run.stderr


def test_sharded_index_of_every_layout_on_four_devices_equals_the_reference():
    run = _run_on_four_devices(INDEX_SCRIPT)
    assert run.returncode == 0 and "SHARDED-INDEX-OK" in run.stdout, run.stdout + run.stderr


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
        got = sharded_match(queries, sharded, rac=rac, k=k)
        want = flash_match(queries, refs, rac=rac, k=k)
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
        (lambda s: sharded_match(np.zeros((1, 3), np.uint32), s, k=5), ValueError, "exceeds"),
        (lambda s: sharded_match(np.zeros((1, 3), np.uint32), s, k=0), ValueError, "k"),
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


# ----------------------------------------------------------------------------- ShardedIndex


@pytest.mark.parametrize("layout", ["dense", "transposed", "hybrid"])
def test_sharded_index_on_one_device_equals_the_reference(layout):
    rng = np.random.default_rng(11)
    refs = sparse_words(rng, (40, 3), ands=2)
    refs[33] = refs[2]  # a tie: 2 wins
    queries = sparse_words(rng, (6, 3), ands=2)
    queries[0] = refs[2]
    queries[5] = 0  # empty: index 0
    index = ShardedIndex.build(refs, layout=layout, frame_size=(12, 8))
    assert len(index.shards) == 1 and index.offsets == (0,)
    assert index.devices == (jax.devices()[0],) and index.frame_size == (12, 8)
    for rac in (True, False):
        for k in (None, 4):
            check_query_frame_size(index, (12, 8))
            got = index.search(queries, k=k, rac=rac)
            for x, y in zip(got, expected(queries, refs, rac=rac, k=k), strict=True):
                x = np.asarray(x)
                assert x.dtype == y.dtype and x.shape == y.shape
                np.testing.assert_array_equal(x, y)
    assert np.asarray(index.search(queries)[0])[[0, 5]].tolist() == [2, 0]
    empty = index.search(np.zeros((0, 3), np.uint32), k=2)
    assert empty[0].shape == (0, 2) and empty[1].dtype == np.float32


def test_sharded_index_refuses_an_index_without_exact_winners():
    with pytest.raises(TypeError, match="ranked"):
        ShardedIndex.from_shards([object()])


class _NoRanked:  # an index class whose shards cannot give exact (s, m, idx) winners
    def __init__(self, n_refs):
        self.n_refs = n_refs

    @classmethod
    def build(cls, packed, *, frame_size=None):
        return cls(len(packed))


_DB = np.ones((4, 3), np.uint32)


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: ShardedIndex.build(_DB, layout="sparse"), ValueError, "layout must be one of"),
        (lambda: ShardedIndex.build(_DB, layout=3), TypeError, "layout"),
        (lambda: ShardedIndex.build(_DB[:0]), ValueError, "empty"),
        (lambda: ShardedIndex.build(_DB.astype(np.int32)), TypeError, "uint32"),
        (lambda: ShardedIndex.build(_DB, devices=[]), ValueError, "devices"),
        (lambda: ShardedIndex.build(_DB, devices=jax.devices() * 2), ValueError, "distinct"),
        (lambda: ShardedIndex.build(_DB, shard_sizes=(2, 2)), ValueError, "2 sizes for 1"),
        (lambda: ShardedIndex.build(_DB, shard_sizes=(3,)), ValueError, "sum to 3"),
        (lambda: ShardedIndex.build(_DB, shard_sizes=(0,)), ValueError, "shard size"),
        (lambda: ShardedIndex.build(_DB, shard_sizes=(4.0,)), TypeError, "shard"),
        (lambda: ShardedIndex.build(_DB, frame_size=(5, 5)), ValueError, "words"),
        (lambda: ShardedIndex.build(_DB).search(np.ones((1, 4), np.uint32)), ValueError, "4 words"),
        (lambda: ShardedIndex.build(_DB).search(_DB, k=5), ValueError, "exceeds"),
        (lambda: ShardedIndex.build(_DB).search(_DB, k=0), ValueError, "k"),
        (lambda: ShardedIndex.build(_DB).search(_DB, rac="no"), TypeError, "rac"),
        (lambda: ShardedIndex.build(_DB, concurrent=1), TypeError, "concurrent"),
        (lambda: ShardedIndex.build(_DB).search(_DB.astype(np.int64)), TypeError, "uint32"),
        (
            lambda: check_query_frame_size(ShardedIndex.build(_DB, frame_size=(12, 8)), (8, 12)),
            ValueError,
            "8x12",
        ),
        (lambda: ShardedIndex.build(_DB, layout=_NoRanked).search(_DB), TypeError, "ranked"),
        (lambda: ShardedIndex.build(_DB, index_options=5), TypeError, "index_options"),
    ],
    ids=[
        "unknown-layout",
        "layout-not-a-class",
        "empty-db",
        "not-uint32",
        "no-devices",
        "repeated-devices",
        "sizes-length",
        "sizes-sum",
        "size-zero",
        "size-float",
        "frame-size-words",
        "query-words",
        "k-too-large",
        "k-zero",
        "rac-not-bool",
        "concurrent-not-bool",
        "queries-not-uint32",
        "frame-size-mismatch",
        "no-ranked",
        "options-not-dict",
    ],
)
def test_sharded_index_validation(call, error, match):
    with pytest.raises(error, match=match):
        call()
