"""flash_jax.hybrid: both layouts agree with an independent reference; the rule's choices."""

import numpy as np
import pytest
from reference import reference_match, reference_top1

import flash_jax as fj
from flash_jax import hybrid
from flash_jax.bits import pack_frames

SHAPE = (45, 86)  # (H, W): 3,870 px, 121 words
FRAME_SIZE = (86, 45)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    refs = pack_frames(rng.random((700, *SHAPE)) < 0.01)
    sparse = pack_frames(rng.random((5, *SHAPE)) < 0.005)
    dense = pack_frames(rng.random((20, *SHAPE)) < 0.3)
    return refs, sparse, dense, fj.HybridIndex.build(refs, frame_size=FRAME_SIZE)


@pytest.mark.parametrize("layout", ["auto", "dense", "transposed"])
@pytest.mark.parametrize("rac", [True, False], ids=["rac", "norac"])
def test_every_layout_gives_the_reference_answer(data, layout, rac):
    refs, sparse, dense, index = data
    queries = np.concatenate([sparse, dense[:3], refs[[9]]])
    idx, score = index.match(queries, rac=rac, layout=layout, query_batch=4)
    np.testing.assert_array_equal(np.asarray(idx), reference_top1(queries, refs, rac=rac)[0])
    want_idx, want_score = fj.flash_match(queries, refs, rac=rac)
    np.testing.assert_array_equal(np.asarray(idx), np.asarray(want_idx))
    np.testing.assert_array_equal(np.asarray(score), np.asarray(want_score))


def test_auto_uses_the_rule_per_batch(data, monkeypatch):
    refs, sparse, dense, index = data
    calls = []
    real_t, real_d = hybrid.transposed_match, hybrid.flash_match
    monkeypatch.setattr(
        hybrid, "transposed_match", lambda q, *a, **k: calls.append("t") or real_t(q, *a, **k)
    )
    monkeypatch.setattr(
        hybrid, "flash_match", lambda q, *a, **k: calls.append("d") or real_d(q, *a, **k)
    )
    queries = np.concatenate([sparse, dense])  # batches of 5: sparse, then 4 of dense queries
    index.match(queries, query_batch=5)
    active = np.bitwise_count(queries).sum(1)
    want = ["t" if fj.prefer_transposed(5, active[i : i + 5]) else "d" for i in range(0, 25, 5)]
    assert calls == want
    assert calls == ["t", "d", "d", "d", "d"]  # the data exercise both branches
    calls.clear()
    idx, _ = index.match(sparse, top_k=2)  # auto sends top-k to the dense kernel
    assert calls == ["d"]
    t_idx, _ = index.match(sparse, top_k=2, layout="transposed")  # the host ranking's top-k
    assert calls == ["d", "t"]
    want = reference_match(sparse, refs, rac=True, k=2)[0]
    np.testing.assert_array_equal(np.asarray(idx), want)
    np.testing.assert_array_equal(np.asarray(t_idx), want)


def test_prefer_transposed_follows_the_cost_model():
    # the documented model, written out here independently of hybrid.py's tables
    def transposed(b, rows):
        if b == 1:
            return 0.35 + 0.0095 * rows if rows <= 240 else 1.5 + 0.0154 * rows
        return 0.1 + 0.0107 * rows if rows <= 240 else 1.55 + 0.0159 * rows

    def dense(b):
        return 32.0 * b if b < 8 else 97.0 + 6.0 * b

    buckets = {3: 15, 27: 30, 60: 60, 90: 90, 170: 180, 300: 480, 500: 960, 2000: 3840}
    for b in (1, 4, 16, 64):
        for k, rows in buckets.items():
            assert fj.transposed._bucket(k) == rows
            assert fj.prefer_transposed(b, k) == (b * transposed(b, rows) < dense(b)), (b, k)
    # the measured winners (experiments/results/transposed, N = 1.3e6)
    assert fj.prefer_transposed(1, 27) and fj.prefer_transposed(1, 500)
    assert fj.prefer_transposed(64, 170) and not fj.prefer_transposed(64, 300)
    assert fj.prefer_transposed(16, 300) and not fj.prefer_transposed(16, 500)
    mixed = [5, 200, 1000]  # per-query active pixels: the costs add up
    want = transposed(3, 15) + transposed(3, 240) + transposed(3, 1920) < dense(3)
    assert fj.prefer_transposed(3, mixed) == want
    with pytest.raises(ValueError, match="n_queries"):
        fj.prefer_transposed(0, 5)
    with pytest.raises(ValueError, match="active_pixels"):
        fj.prefer_transposed(2, [-1, 3])
    with pytest.raises(ValueError, match="one per query"):
        fj.prefer_transposed(3, [5, 6])
    with pytest.raises(TypeError, match="integers"):
        fj.prefer_transposed(1, 2.5)


def test_bad_input(data):
    refs, sparse, _, index = data
    with pytest.raises(ValueError, match="layout"):
        index.match(sparse, layout="fastest")
    with pytest.raises(ValueError, match="query_batch"):
        index.match(sparse, query_batch=0)
    with pytest.raises(ValueError, match="different frame sizes"):
        index.match(sparse[:, :100])
    with pytest.raises(TypeError, match="uint32"):
        index.match(sparse.astype(np.int32))
    idx, score = index.match(sparse[:0])
    assert idx.shape == (0,) and score.shape == (0,)
    other = fj.build_transposed_index(refs[:-1], frame_size=FRAME_SIZE)
    with pytest.raises(ValueError, match="different databases"):
        fj.HybridIndex(dense=index.dense, transposed=other)
    with pytest.raises(TypeError, match="PreparedRefs"):
        fj.HybridIndex(dense=refs, transposed=index.transposed)
