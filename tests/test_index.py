"""flash_jax.search.index: every index satisfies one contract (signatures, ranked winners).

The winners of ``ranked`` are compared with the independent Fraction / Python
loop references of tests/reference.py and of this file (exact integers).
"""

import dataclasses
import inspect

import numpy as np
import pytest
import test_hybrid
from reference import reference_match, unpack

import flash_jax as fj
from flash_jax.bits import pack_frames
from flash_jax.search import (
    CountIndex,
    DenseIndex,
    DistributedIndex,
    HybridIndex,
    Index,
    PrunedIndex,
    ShardedIndex,
    TransposedIndex,
)

SHAPE = (9, 14)  # (H, W): 126 pixels, 4 words
FRAME_SIZE = (14, 9)
INDEXES = (
    DenseIndex,
    TransposedIndex,
    HybridIndex,
    ShardedIndex,
    CountIndex,
    PrunedIndex,
    DistributedIndex,
)
MODEL = test_hybrid.MODEL  # fixed coefficients: the choice does not depend on this machine


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(5)
    frames = rng.random((45, *SHAPE)) < rng.random((45, 1, 1)) * 0.4
    frames[31] = frames[3]  # a tie: 3 wins
    refs = pack_frames(frames)
    q = rng.random((6, *SHAPE)) < 0.2
    q[0] = frames[3]
    q[5] = False  # an empty query: index 0
    return refs, pack_frames(q)


def test_every_index_has_the_same_search_signature():
    want = inspect.signature(Index.search)
    assert list(want.parameters) == ["self", "queries", "k", "rac"]
    for cls in INDEXES:
        assert inspect.signature(cls.search) == want, cls.__name__
        got = inspect.signature(cls.ranked)
        assert list(got.parameters) == ["self", "queries", "k", "rac"], cls.__name__
        assert all(
            p.kind is inspect.Parameter.KEYWORD_ONLY
            for n, p in got.parameters.items()
            if n in ("k", "rac")
        )


def _built(refs):
    return {
        "dense": DenseIndex.build(refs, frame_size=FRAME_SIZE, query_batch=4),
        "transposed": TransposedIndex.build(refs, frame_size=FRAME_SIZE),
        "hybrid": HybridIndex.build(refs, frame_size=FRAME_SIZE, cost_model=MODEL),
        "sharded": ShardedIndex.build(refs, frame_size=FRAME_SIZE, shard_sizes=None),
        "pruned": PrunedIndex.build(refs, frame_size=FRAME_SIZE, cost_model=MODEL),
    }


@pytest.mark.parametrize("rac", [True, False], ids=["rac", "norac"])
def test_ranked_gives_the_exact_winners_of_every_flash_index(data, rac):
    refs, queries = data
    idx, s, m, _ = reference_match(queries, refs, rac=rac, k=4)
    for name, index in _built(refs).items():
        assert isinstance(index, Index), name
        assert (index.n_refs, index.n_words, index.frame_size) == (45, 4, FRAME_SIZE), name
        for k in (1, 4):
            got = index.ranked(queries, k=k, rac=rac)
            for x, want in zip(got, (s, m, idx), strict=True):
                assert isinstance(x, np.ndarray) and x.dtype == np.int64, name
                np.testing.assert_array_equal(x, want[:, :k], err_msg=f"{name} k={k}")
        # search is ranked's winners with their scores, for k=None the first column
        s_idx, _ = index.search(queries, rac=rac)
        np.testing.assert_array_equal(np.asarray(s_idx), idx[:, 0], err_msg=name)
        empty = index.ranked(queries[:0], k=2, rac=rac)
        assert all(x.shape == (0, 2) and x.dtype == np.int64 for x in empty), name


class _LoopIndex:
    """A user's index: plain Python loops over the bits, written here from the contract."""

    def __init__(self, refs):
        self.bits = unpack(refs)
        self.n_refs, self.n_words, self.frame_size = len(refs), refs.shape[1], None

    def ranked(self, queries, *, k, rac):
        out = []
        for q in unpack(queries):
            cand = []
            for i, r in enumerate(self.bits):
                s = int((q & r).sum())
                m = max(int(r.sum()), int(q.sum()), 1) if rac else 1
                cand.append((s, m, i))
            # higher s / m first (cross-multiplied), then the lower index
            for a in range(len(cand)):
                for b in range(len(cand) - 1 - a):
                    x, y = cand[b], cand[b + 1]
                    if x[0] * y[1] < y[0] * x[1]:
                        cand[b], cand[b + 1] = y, x
            out.append(cand[:k])
        arr = np.array(out, np.int64).reshape(len(out), k, 3)
        return arr[..., 0], arr[..., 1], arr[..., 2]

    def search(self, queries, *, k=None, rac=True):
        raise NotImplementedError  # the sharded wrapper needs ranked only


def test_a_sharded_index_wraps_any_object_of_the_contract(data):
    refs, queries = data
    parts = [_LoopIndex(refs[:20]), DenseIndex.build(refs[20:33]), _LoopIndex(refs[33:])]
    index = ShardedIndex.from_shards(parts, frame_size=FRAME_SIZE)
    assert index.offsets == (0, 20, 33) and index.n_refs == 45 and index.n_words == 4
    for rac in (True, False):
        want_idx, want_s, want_m, _ = reference_match(queries, refs, rac=rac, k=3)
        s, m, idx = index.ranked(queries, k=3, rac=rac)
        np.testing.assert_array_equal(idx, want_idx)
        np.testing.assert_array_equal(s, want_s)
        np.testing.assert_array_equal(m, want_m)
        got, score = index.search(queries, rac=rac)
        want, want_score = fj.flash_match(queries, refs, rac=rac)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        np.testing.assert_array_equal(np.asarray(score), np.asarray(want_score))
    with pytest.raises(ValueError, match="different words"):
        ShardedIndex.from_shards([DenseIndex.build(refs), DenseIndex.build(refs[:, :3])])
    with pytest.raises(ValueError, match="empty"):
        ShardedIndex.from_shards([])
    counts = CountIndex.build(np.ones((3, 2, 2), np.uint8))
    with pytest.raises(TypeError, match="lower first"):
        ShardedIndex.from_shards([counts])


@pytest.mark.parametrize("k", [None, 1, 2])
def test_hybrid_search_uses_the_layouts_of_its_plan(data, k, monkeypatch):
    # search and plan are one rule: every batch is searched in the layout plan gives it
    refs, _ = data
    rng = np.random.default_rng(9)
    sparse = pack_frames(rng.random((4, *SHAPE)) < 0.03)
    dense = pack_frames(rng.random((4, *SHAPE)) < 0.6)
    queries = np.concatenate([sparse, dense])
    # a bucket row costs 1 ns per reference: 15-row (sparse) queries transposed, 90-row dense
    model = dataclasses.replace(MODEL, transposed_row=1e-9)
    index = HybridIndex.build(refs, frame_size=FRAME_SIZE, cost_model=model, query_batch=4)
    calls = []
    for cls, tag in ((DenseIndex, "dense"), (TransposedIndex, "transposed")):
        real = cls.search
        monkeypatch.setattr(
            cls, "search", lambda *a, real=real, tag=tag, **kw: calls.append(tag) or real(*a, **kw)
        )
    got, _ = index.search(queries, k=k)
    plan = index.plan(queries, k=k)
    assert calls == [chosen for _, _, chosen in plan]
    if k is None or k == 1:
        assert calls == ["transposed", "dense"]  # the data exercise both layouts
    else:
        assert calls == ["dense"]  # top-k: the dense layout
    want = reference_match(queries, refs, rac=True, k=k or 1)[0]
    np.testing.assert_array_equal(np.asarray(got).reshape(len(queries), -1), want)


def _count_reference(queries, refs, *, masked, rac, k):
    """Exact ``(key, m, idx)`` of the k best by Python loops: lower key first, ties -> index."""
    out = []
    for q in queries.reshape(len(queries), -1).astype(np.int64):
        qa = int(np.count_nonzero(q))
        rows = []
        for i, r in enumerate(refs.reshape(len(refs), -1).astype(np.int64)):
            d = sum(abs(int(a) - int(b)) for a, b in zip(q, r, strict=True) if a > 0 or not masked)
            key = d * max(int(np.count_nonzero(r)), qa) if rac else d
            rows.append((key, max(qa, 1) if rac else 1, i))
        out.append(sorted(rows)[:k])
    arr = np.array(out, np.int64)
    return arr[..., 0], arr[..., 1], arr[..., 2]


@pytest.mark.parametrize(("masked", "rac"), [(False, False), (True, False), (True, True)])
def test_count_index_ranks_lower_first_exactly(masked, rac):
    rng = np.random.default_rng(12)
    refs = np.where(rng.random((23, 5, 6)) < 0.4, rng.integers(1, 9, (23, 5, 6)), 0)
    refs = refs.astype(np.uint8)
    refs[17] = refs[4]  # a tie: 4 wins
    queries = np.concatenate([refs[[4, 9]], np.zeros((1, 5, 6), np.uint8)])
    index = CountIndex.build(refs, ref_chunk=8, masked=masked)
    assert isinstance(index, Index) and not index.higher_is_better
    assert (index.n_refs, index.n_words, index.frame_size) == (23, 30, (6, 5))
    key, m, idx = _count_reference(queries, refs, masked=masked, rac=rac, k=5)
    got = index.ranked(queries, k=5, rac=rac)
    for x, want in zip(got, (key, m, idx), strict=True):
        assert x.dtype == np.int64
        np.testing.assert_array_equal(x, want)
    s_idx, s_score = index.search(queries, k=5, rac=rac)
    np.testing.assert_array_equal(np.asarray(s_idx), idx)
    # the scores are float32 D * w' (XLA may divide through a reciprocal: within 1 ulp)
    want_score = key.astype(np.float64) / m
    np.testing.assert_allclose(np.asarray(s_score), want_score, rtol=2e-7, atol=0)
    one, _ = dataclasses.replace(index, query_batch=2).search(queries, rac=rac)
    np.testing.assert_array_equal(np.asarray(one), idx[:, 0])
