"""flash_jax.search against an independent numpy / Fraction reference (exact equality)."""

import numpy as np
import pytest
from reference import reference_match, unpack

from flash_jax.bits import pack_frames
from flash_jax.search import (
    DenseIndex,
    dense,
    flash_match,
    flash_overlaps,
    flash_scores,
    prepare_refs,
    ranking,
)

# ------------------------------------------------ helpers (the reference: tests/reference.py)


def random_frames(rng, n, shape, density):
    """Packed random binary frames ``(n, words)`` of the given density."""
    return pack_frames(rng.random((n, *shape)) < density)


def assert_matches(queries, refs, *, rac, k=None, prepared=None, **kw):
    target = refs if prepared is None else prepared
    idx, score = flash_match(queries, target, rac=rac, k=k, **kw)
    want_idx, want_s, want_m, q_pop = reference_match(queries, refs, rac=rac, k=k or 1)
    idx, score = np.asarray(idx), np.asarray(score)
    if k is None:
        want_idx, want_s, want_m = want_idx[:, 0], want_s[:, 0], want_m[:, 0]
    else:
        q_pop = q_pop[:, None]
    np.testing.assert_array_equal(idx, want_idx)
    if rac:
        want_score = (
            q_pop.astype(np.float32) * want_s.astype(np.float32) / want_m.astype(np.float32)
        )
    else:
        want_score = want_s.astype(np.float32)
    np.testing.assert_array_equal(score, want_score)


# ----------------------------------------------------------------------------- exactness

DENSITIES = {"0.05%": 0.0005, "0.5%": 0.005, "9%": 0.09, "50%": 0.5}


SMALL = (12, 20)  # 240 px, 8 words: structural tests compile fast


@pytest.mark.parametrize("density", DENSITIES.values(), ids=DENSITIES.keys())
def test_matches_fraction_reference(density):
    # the same shapes for every density: 4 compilations (rac x layout) in all
    rng = np.random.default_rng(int(density * 1e4))
    refs = random_frames(rng, 300, (45, 86), density)
    for n_query in (3, 21):  # references in lanes / queries in lanes
        queries = np.concatenate([random_frames(rng, n_query - 1, (45, 86), density), refs[7:8]])
        for rac in (True, False):
            assert_matches(queries, refs, rac=rac, ref_chunk=64)


@pytest.mark.parametrize("n_query", [2, 16], ids=["refs-in-lanes", "queries-in-lanes"])
def test_ties_go_to_lowest_index_across_chunks(n_query):
    rng = np.random.default_rng(1)
    base = random_frames(rng, 1, SMALL, 0.3)
    refs = np.repeat(base, 40, axis=0)  # 40 identical references over 5 chunks of 8
    refs[:3] = 0
    queries = np.repeat(base, n_query, axis=0)
    for rac in (True, False):
        idx, _ = flash_match(queries, refs, rac=rac, ref_chunk=8)
        np.testing.assert_array_equal(np.asarray(idx), 3)


def test_ties_with_sub_ms_overlaps():
    # S in 0..3 everywhere: thousands of exact ties between different (S, |R|)
    rng = np.random.default_rng(2)
    refs = random_frames(rng, 300, (45, 86), 0.002)
    queries = random_frames(rng, 21, (45, 86), 0.004)
    for rac in (True, False):
        assert_matches(queries, refs, rac=rac, ref_chunk=64)
        assert_matches(queries[:3], refs, rac=rac, ref_chunk=64)


def test_float32_collisions_are_resolved_exactly():
    # Fractions that round to the same float32: S/M = 5001/5003 vs 5000/5002 differ by
    # ~8e-8 relative; build refs with controlled |R| and S against one dense query.
    n_px = 86 * 65
    q = np.zeros(n_px, bool)
    q[:5000] = True
    rows = []
    for s, extra in [(4999, 2), (5000, 2), (4998, 1), (5000, 3), (5000, 2)]:
        r = np.zeros(n_px, bool)
        r[:s] = True
        r[5000 : 5000 + extra] = True
        rows.append(r)
    refs = pack_frames(np.array(rows).reshape(-1, 65, 86))
    queries = pack_frames(q.reshape(1, 65, 86))
    for rac in (True, False):
        assert_matches(queries, refs, rac=rac, k=2)
        assert_matches(np.repeat(queries, 9, 0), refs, rac=rac)


def test_rac_boundaries():
    # |R| == |Q|, |R| == |Q| + 1, |R| == 0, and |R| < |Q|
    n_px = 86 * 45
    q = np.zeros(n_px, bool)
    q[:10] = True

    def ref(ones, extra):
        r = np.zeros(n_px, bool)
        r[:ones] = True
        r[100 : 100 + extra] = True
        return r

    rows = [ref(0, 0), ref(10, 0), ref(10, 1), ref(9, 0), ref(9, 1), ref(10, 2), ref(8, 0)]
    refs = pack_frames(np.array(rows).reshape(-1, 45, 86))
    queries = pack_frames(q.reshape(1, 45, 86))
    for rac in (True, False):
        assert_matches(queries, refs, rac=rac, k=3)
    idx, score = flash_match(queries, refs, rac=True, k=3)
    np.testing.assert_array_equal(np.asarray(idx)[0], [1, 2, 3])
    np.testing.assert_allclose(np.asarray(score)[0], [10, 100 / 11, 9])
    want = [10, 100 / 11, 9, 9, 100 / 12, 8, 0]
    np.testing.assert_allclose(flash_scores(queries, refs)[0, [1, 2, 3, 4, 5, 6, 0]], want)


def test_empty_queries_get_index_zero():
    rng = np.random.default_rng(3)
    refs = random_frames(rng, 50, SMALL, 0.05)
    for n_query in (1, 5, 16):
        queries = np.zeros((n_query, refs.shape[1]), np.uint32)
        for rac in (True, False):
            idx, score = flash_match(queries, refs, rac=rac, ref_chunk=16)
            np.testing.assert_array_equal(np.asarray(idx), 0)
            np.testing.assert_array_equal(np.asarray(score), 0)
    empty_db = np.zeros_like(refs)
    idx, score = flash_match(refs[:3], empty_db)
    np.testing.assert_array_equal(np.asarray(idx), 0)
    np.testing.assert_array_equal(np.asarray(score), 0)


@pytest.mark.parametrize("n_query", [1, 17])
def test_database_of_one_frame(n_query):
    rng = np.random.default_rng(4)
    refs = random_frames(rng, 1, SMALL, 0.2)
    queries = random_frames(rng, n_query, SMALL, 0.2)
    assert_matches(queries, refs, rac=True)
    assert_matches(queries, refs, rac=False, k=1)


@pytest.mark.parametrize("n_refs,chunk", [(129, 32), (100, 64), (33, 1), (37, 4)])
def test_database_not_a_multiple_of_the_chunk(n_refs, chunk):
    rng = np.random.default_rng(n_refs)
    refs = random_frames(rng, n_refs, SMALL, 0.1)
    queries = np.concatenate([random_frames(rng, 10, SMALL, 0.1), refs[-1:]])
    prepared = prepare_refs(refs, ref_chunk=chunk)
    assert prepared.chunk == min(chunk, 1 << (n_refs - 1).bit_length())
    assert_matches(queries, refs, prepared=prepared, rac=True)
    assert_matches(queries[:2], refs, prepared=prepared, rac=True)
    idx, _ = flash_match(refs[-1:], prepared, rac=False)
    assert int(np.asarray(idx)[0]) <= n_refs - 1


@pytest.mark.parametrize(
    "n_refs,chunk,block", [(200, 16, 64), (130, 8, 32), (97, 32, 32), (50, 4, 1)]
)
def test_database_in_several_blocks(n_refs, chunk, block):
    rng = np.random.default_rng(n_refs + block)
    refs = random_frames(rng, n_refs, SMALL, 0.1)
    # the same frame in the last two blocks and at the very end: ties across blocks
    refs[n_refs // 2] = refs[-1] = refs[3 * n_refs // 4]
    prepared = prepare_refs(refs, ref_chunk=chunk, ref_block=block)
    size = prepared.block_refs
    assert size % chunk == 0 and size <= max(block, chunk)
    assert (prepared.n_blocks - 1) * size < n_refs <= prepared.n_blocks * size
    assert prepared.n_blocks * size - n_refs < prepared.n_blocks * chunk  # little padding
    assert prepared.n_blocks > 1
    np.testing.assert_array_equal(prepared.popcounts, np.bitwise_count(refs).sum(1))
    queries = np.concatenate([random_frames(rng, 8, SMALL, 0.1), refs[-1:], refs[:1]])
    for n_query in (3, 10):  # refs in lanes, queries in lanes
        for rac in (True, False):
            assert_matches(queries[-n_query:], refs, prepared=prepared, rac=rac)
            assert_matches(queries[-n_query:], refs, prepared=prepared, rac=rac, k=5)


@pytest.mark.parametrize("n_query", [4, 19], ids=["refs-in-lanes", "queries-in-lanes"])
@pytest.mark.parametrize("rac", [True, False], ids=["rac", "norac"])
def test_top_k(n_query, rac):
    rng = np.random.default_rng(5)
    refs = random_frames(rng, 150, SMALL, 0.05)
    queries = random_frames(rng, n_query, SMALL, 0.05)
    assert_matches(queries, refs, rac=rac, k=3, ref_chunk=32)
    assert_matches(queries, refs[:4], rac=rac, k=4, ref_chunk=2)  # the whole database


def test_query_batches_and_padding():
    rng = np.random.default_rng(6)
    refs = random_frames(rng, 200, SMALL, 0.1)
    queries = random_frames(rng, 37, SMALL, 0.1)
    want, _ = flash_match(queries, refs, query_batch=64)
    for batch in (1, 8, 20):
        got, _ = flash_match(queries, refs, query_batch=batch, ref_chunk=32)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert_matches(queries, refs, rac=True, query_batch=20, ref_chunk=32)


def test_no_recompilation_on_new_data_of_the_same_shapes():
    rng = np.random.default_rng(7)
    for n_query in (3, 24):
        refs = prepare_refs(random_frames(rng, 100, SMALL, 0.05), ref_chunk=32)
        flash_match(random_frames(rng, n_query, SMALL, 0.05), refs)
        before = dense._TRACE_COUNT["search"]
        refs2 = prepare_refs(random_frames(rng, 100, SMALL, 0.2), ref_chunk=32)
        flash_match(random_frames(rng, n_query, SMALL, 0.3), refs2)
        flash_match(random_frames(rng, n_query, SMALL, 0.01), refs)
        assert dense._TRACE_COUNT["search"] == before


def test_wide_full_resolution_path():
    # 346x260 = 89,960 pixels (2,812 words): products overflow int32 -> 2-limb comparison
    rng = np.random.default_rng(8)
    refs = random_frames(rng, 24, (260, 346), 0.3)
    queries = np.concatenate([random_frames(rng, 2, (260, 346), 0.3), refs[5:6]])
    assert refs.shape[1] * 32 > ranking.SMALL_PRODUCTS
    for rac in (True, False):
        assert_matches(queries, refs, rac=rac, ref_chunk=8)


def test_overlaps_and_scores_match_reference():
    rng = np.random.default_rng(9)
    refs = random_frames(rng, 40, SMALL, 0.2)
    queries = random_frames(rng, 6, SMALL, 0.2)
    want = unpack(queries) @ unpack(refs).T
    np.testing.assert_array_equal(flash_overlaps(queries, refs), want)
    q_pop, r_pop = unpack(queries).sum(1), unpack(refs).sum(1)
    m = np.maximum(np.maximum(r_pop[None], q_pop[:, None]), 1)
    np.testing.assert_allclose(flash_scores(queries, refs), q_pop[:, None] * want / m, rtol=1e-15)
    np.testing.assert_array_equal(flash_scores(queries, refs, rac=False), want)


def test_prepared_refs_layout():
    rng = np.random.default_rng(10)
    refs = random_frames(rng, 70, SMALL, 0.2)
    prepared = prepare_refs(refs, ref_chunk=32)
    assert isinstance(prepared, DenseIndex)
    assert (prepared.n_refs, prepared.n_words, prepared.chunk) == (70, refs.shape[1], 32)
    np.testing.assert_array_equal(prepared.popcounts, np.bitwise_count(refs).sum(1))
    assert (prepared.n_blocks, prepared.block_refs) == (1, 96)  # 3 chunks, the last padded


def test_validation_errors():
    rng = np.random.default_rng(11)
    refs = random_frames(rng, 10, SMALL, 0.2)
    with pytest.raises(TypeError, match="uint32"):
        flash_match(refs.astype(np.int64), refs)
    with pytest.raises(ValueError, match="shape"):
        flash_match(refs[0], refs)
    with pytest.raises(ValueError, match="different frame sizes"):
        flash_match(refs[:, :-1], refs)
    with pytest.raises(ValueError, match="empty"):
        prepare_refs(refs[:0])
    with pytest.raises(ValueError, match="power of two"):
        prepare_refs(refs, ref_chunk=48)
    with pytest.raises(ValueError, match="power of two"):
        prepare_refs(refs, ref_chunk=0)
    with pytest.raises(ValueError, match="ref_block must be a positive power of two"):
        prepare_refs(refs, ref_block=1000)
    with pytest.raises(ValueError, match="exceeds the database size"):
        flash_match(refs, refs, k=11)
    with pytest.raises(ValueError, match="k"):
        flash_match(refs, refs, k=0)
    with pytest.raises(ValueError, match="query_batch"):
        flash_match(refs, refs, query_batch=0)
    with pytest.raises(ValueError, match="zero words"):
        flash_match(np.zeros((1, 0), np.uint32), refs)
    with pytest.raises(ValueError, match="pixels per frame"):
        flash_match(np.zeros((1, 5000), np.uint32), np.zeros((1, 5000), np.uint32))
    with pytest.raises(ValueError, match="too large"):
        flash_overlaps(np.zeros((9000, 1), np.uint32), np.zeros((9000, 1), np.uint32))
    idx, score = flash_match(refs[:0], refs)
    assert idx.shape == (0,) and score.shape == (0,)
    idx, score = flash_match(refs[:0], refs, k=2)
    assert idx.shape == (0, 2)
