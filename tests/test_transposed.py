"""flash_jax.transposed against flash_match and an independent numpy / Fraction reference."""

import unittest.mock
from fractions import Fraction

import jax
import numpy as np
import pytest
from reference import reference_match, reference_top1, unpack

from flash_jax.bits import pack_frames
from flash_jax.search import flash_match, ranking, transposed
from flash_jax.search import transposed_programs as transposed_kernels
from flash_jax.search.transposed import TransposedIndex, build_transposed_index, transposed_match

SHAPE = (45, 86)  # (H, W): 3,870 px, 121 words
FRAME_SIZE = (86, 45)
SMALL = (24, 40)  # 960 px, 30 words: dense cases compile smaller buckets
DENSITIES = {
    "0.05%": (0.0005, SHAPE),
    "0.5%": (0.005, SHAPE),
    "9%": (0.09, SMALL),
    "40%": (0.4, SMALL),
}


def random_frames(rng, n, density, shape=SHAPE):
    return pack_frames(rng.random((n, *shape)) < density)


RANKINGS = (None, False)  # the CPU default (host ranking) and the device ranking (any backend)


def check(queries, refs, index, *, rac, dense=True, rankings=RANKINGS):
    want_i, want_s = reference_top1(queries, refs, rac=rac)
    for host_ranking in rankings:
        idx, score = transposed_match(queries, index, rac=rac, host_ranking=host_ranking)
        idx, score = np.asarray(idx), np.asarray(score)
        assert idx.dtype == np.int32 and score.dtype == np.float32
        np.testing.assert_array_equal(idx, want_i, err_msg=f"host_ranking={host_ranking}")
        np.testing.assert_array_equal(score, want_s, err_msg=f"host_ranking={host_ranking}")
    if dense:
        d_idx, d_score = flash_match(queries, refs, rac=rac)
        np.testing.assert_array_equal(idx, np.asarray(d_idx))
        np.testing.assert_array_equal(score, np.asarray(d_score))


@pytest.mark.parametrize(("density", "shape"), DENSITIES.values(), ids=DENSITIES.keys())
def test_matches_reference_and_flash_match(density, shape):
    # 40 % of 960 px: ~384 active pixels (all in the 480-row bucket), the > 240-row loop path
    rng = np.random.default_rng(int(density * 1e5))
    refs = random_frames(rng, 1100, density, shape)  # 3 blocks of 512, the last one padded
    index = build_transposed_index(refs, frame_size=shape[::-1], ref_chunk=512)
    assert len(index.blocks) == 3 and index.chunk == 512
    queries = np.concatenate([random_frames(rng, 6, density, shape), refs[[5, 1099]]])
    for rac in (True, False):
        check(queries, refs, index, rac=rac)


def test_ties_go_to_lowest_index():
    rng = np.random.default_rng(1)
    base = random_frames(rng, 1, 0.01)
    refs = random_frames(rng, 1300, 0.01)
    refs[[600, 1030, 1031, 1299]] = base  # the same frame in two blocks (of 512)
    index = build_transposed_index(refs, ref_chunk=512)
    assert len(index.blocks) == 3
    # a query equal to `base` ties at 600, 1030, 1031, 1299; S=0 ties everywhere for a far query
    queries = np.concatenate([base, np.zeros((1, refs.shape[1]), np.uint32)])
    for rac in (True, False):
        check(queries, refs, index, rac=rac)
        assert int(np.asarray(transposed_match(base, index, rac=rac)[0])[0]) == 600


def tie_case(rng):
    refs = random_frames(rng, 2048, 0.002)
    query = random_frames(rng, 1, 0.002)
    twin = query | random_frames(rng, 1, 0.002)  # contains the query: S = |Q|
    refs[[100, 700, 1500, 2000]] = twin  # 4 segments (0, 1, 2, 3) of one block
    refs[[1200, 1800]] = query  # S = |Q| with a smaller |R|: the RAC winner
    index = build_transposed_index(refs, ref_chunk=4096)
    assert len(index.blocks) == 1
    queries = np.concatenate([query, twin, random_frames(rng, 3, 0.002)])
    return refs, index, queries


@pytest.mark.parametrize("segments", [1, 2], ids=["1-candidate-segment", "2-candidate-segments"])
@pytest.mark.parametrize("host_ranking", RANKINGS, ids=["host", "device"])
def test_ties_in_more_segments_than_the_fast_paths_rank(monkeypatch, segments, host_ranking):
    # the device fast path gathers at most _CAND_SEGMENTS segments of 512 references; with
    # candidates in more segments, passes for strictly better ones must give the same
    # answer. The host ranking hands such blocks to these passes too (forced here).
    monkeypatch.setattr(transposed_kernels, "_CAND_SEGMENTS", segments)
    monkeypatch.setattr(transposed, "_host_affordable", lambda *args: False)
    full_passes = []
    slow = transposed.better_kernel

    def counted(*args, **kwargs):
        full_passes.append(1)
        return slow(*args, **kwargs)

    monkeypatch.setattr(transposed, "better_kernel", counted)
    refs, index, queries = tie_case(np.random.default_rng(11))
    for rac in (True, False):
        check(queries, refs, index, rac=rac, dense=False, rankings=(host_ranking,))
    assert full_passes  # the extra passes ran (twin ties in 4 segments without RAC)


def test_host_ranking_resolves_ties_across_segments_without_the_device_ranking(monkeypatch):
    # with the default limits the CPU default ranks the tied segments on the host alone
    # (without RAC the twins tie in 4 segments: only the first is ranked)
    def fail(*args, **kwargs):
        raise AssertionError("the device ranking ran")

    monkeypatch.setattr(transposed, "resolve_kernel", fail)
    refs, index, queries = tie_case(np.random.default_rng(11))
    for rac in (True, False):
        check(queries, refs, index, rac=rac, dense=False, rankings=(None, True))


@pytest.mark.parametrize("ref_chunk", [512, 4096], ids=["3-blocks", "1-block-3-segments"])
@pytest.mark.parametrize("k", [1, 3, 10])
def test_top_k_matches_reference_and_flash_match(k, ref_chunk):
    rng = np.random.default_rng(20 + k)
    refs = random_frames(rng, 1100, 0.005)  # the last block (or segment) padded
    refs[[10, 600, 1090]] = refs[300]  # ties across blocks / segments
    index = build_transposed_index(refs, frame_size=FRAME_SIZE, ref_chunk=ref_chunk)
    empty = np.zeros((1, refs.shape[1]), np.uint32)  # every reference at 0: the first k win
    queries = np.concatenate([random_frames(rng, 4, 0.005), refs[[300]], empty])
    for rac in (True, False):
        idx, score = transposed_match(queries, index, rac=rac, k=k)
        idx, score = np.asarray(idx), np.asarray(score)
        assert idx.shape == score.shape == (len(queries), k)
        want_idx, want_s, want_m, q_pop = reference_match(queries, refs, rac=rac, k=k)
        np.testing.assert_array_equal(idx, want_idx)
        if rac:
            want_score = q_pop[:, None].astype(np.float32) * want_s.astype(np.float32)
            want_score = want_score / want_m.astype(np.float32)
        else:
            want_score = want_s.astype(np.float32)
        np.testing.assert_array_equal(score, want_score)
        d_idx, d_score = flash_match(queries, refs, rac=rac, k=k)
        np.testing.assert_array_equal(idx, np.asarray(d_idx))
        np.testing.assert_array_equal(score, np.asarray(d_score))
    assert list(idx[-1]) == list(range(k))  # the empty query, without RAC as well
    single, _ = transposed_match(queries[:1], index, k=k)
    assert single.shape == (1, k)


@pytest.mark.parametrize("ref_chunk", [2048, 512], ids=["1-block", "3-blocks"])
def test_top_k_when_fewer_segments_than_k_overlap_the_query(ref_chunk):
    # one reference far into the database overlaps the query, all others score 0:
    # the k best are that reference, then the lowest indices (once each)
    frames = np.zeros((1500,) + SHAPE, bool)
    frames[:, 0, 5] = True
    frames[1400, 0, 5], frames[1400, 1, 1] = False, True
    frames[700, 1, 1] = True  # a second overlap, in another segment and block
    refs = pack_frames(frames)
    query = np.zeros((1,) + SHAPE, bool)
    query[0, 1, 1] = True
    queries = pack_frames(query)
    index = build_transposed_index(refs, frame_size=FRAME_SIZE, ref_chunk=ref_chunk)
    for rac in (True, False):
        for k in (1, 3, 600):
            idx, score = transposed_match(queries, index, rac=rac, k=k)
            want_idx = reference_match(queries, refs, rac=rac, k=k)[0]
            np.testing.assert_array_equal(np.asarray(idx), want_idx)
            d_idx, d_score = flash_match(queries, refs, rac=rac, k=k)
            np.testing.assert_array_equal(np.asarray(idx), np.asarray(d_idx))
            np.testing.assert_array_equal(np.asarray(score), np.asarray(d_score))
    assert list(np.asarray(idx)[0, :3]) == [700, 1400, 0]  # no RAC: a tie at S = 1


def test_top_k_of_the_whole_database_and_its_limits():
    rng = np.random.default_rng(21)
    refs = random_frames(rng, 40, 0.05)
    refs[7] = refs[30]
    index = build_transposed_index(refs, frame_size=FRAME_SIZE)
    queries = random_frames(rng, 3, 0.05)
    for rac in (True, False):
        idx, _ = transposed_match(queries, index, rac=rac, k=40)
        np.testing.assert_array_equal(
            np.asarray(idx), reference_match(queries, refs, rac=rac, k=40)[0]
        )
    with pytest.raises(ValueError, match="exceeds the database size"):
        transposed_match(queries, index, k=41)
    with pytest.raises(ValueError, match="k"):
        transposed_match(queries, index, k=0)
    with pytest.raises(NotImplementedError, match="host ranking"):
        transposed_match(queries, index, k=2, host_ranking=False)
    idx, score = transposed_match(queries[:0], index, k=2)
    assert idx.shape == score.shape == (0, 2)


def test_rac_ties_between_different_fractions():
    # S/max(R,Q): 1/2 (ref 3) equals 2/4 (ref 1): lowest index wins; 3/8 loses
    frames = np.zeros((4, 2, 16), bool)
    frames[0, 0, :8] = True  # S=1 of 8? query below has 2 px
    frames[1, 0, [0, 1, 8, 9]] = True  # R=4, S=2 -> 2/4
    frames[2, 1, :8] = True  # S=0
    frames[3, 0, [0, 15]] = True  # R=2, S=1 -> 1/2
    refs = pack_frames(frames)
    query = np.zeros((1, 2, 16), bool)
    query[0, 0, [0, 1]] = True
    queries = pack_frames(query)
    index = build_transposed_index(refs, frame_size=(16, 2))
    for rac in (True, False):
        check(queries, refs, index, rac=rac)
    assert int(np.asarray(transposed_match(queries, index)[0])[0]) == 1


def test_empty_queries_and_single_frame_database():
    rng = np.random.default_rng(2)
    refs = random_frames(rng, 1, 0.005)
    index = build_transposed_index(refs, frame_size=FRAME_SIZE)
    assert index.n_refs == 1
    queries = np.concatenate(
        [np.zeros((2, refs.shape[1]), np.uint32), random_frames(rng, 3, 0.005)]
    )
    for rac in (True, False):
        check(queries, refs, index, rac=rac)
    idx, score = transposed_match(queries[:1], index)
    assert int(idx[0]) == 0 and float(score[0]) == 0.0
    # no queries at all
    idx, score = transposed_match(np.zeros((0, refs.shape[1]), np.uint32), index)
    assert idx.shape == (0,) and score.shape == (0,)


def sparse_queries(rng, ks, n_pixels):
    frames = np.zeros((len(ks), n_pixels), bool)
    for row, k in zip(frames, ks, strict=True):
        row[rng.choice(n_pixels, size=k, replace=False)] = True
    return frames


@pytest.mark.parametrize("ks", [(14, 15, 16), (29, 30, 31, 44, 46), (119, 120, 121)], ids=str)
def test_k_across_bucket_boundaries(ks):
    rng = np.random.default_rng(sum(ks))
    n_pixels = SHAPE[0] * SHAPE[1]
    refs = random_frames(rng, 77, 0.08)
    queries = pack_frames(sparse_queries(rng, ks, n_pixels).reshape(-1, *SHAPE))
    buckets = {transposed.bucket(k) for k in ks}
    assert len(buckets) >= 2
    index = build_transposed_index(refs, frame_size=FRAME_SIZE)
    for rac in (True, False):
        check(queries, refs, index, rac=rac, dense=False)


def test_frames_of_every_bit_without_frame_size():
    rng = np.random.default_rng(3)
    refs = random_frames(rng, 50, 0.1, shape=(3, 10))  # 30 px -> 1 word, 2 padding bits
    index = build_transposed_index(refs)
    assert index.n_pixels == 32
    check(random_frames(rng, 5, 0.1, shape=(3, 10)), refs, index, rac=True)


def test_transposition_round_trip():
    rng = np.random.default_rng(4)
    refs = random_frames(rng, 700, 0.05)
    index = build_transposed_index(refs, frame_size=FRAME_SIZE, ref_chunk=512)
    n_pixels = SHAPE[0] * SHAPE[1]
    rows = np.asarray(index.rows)
    assert rows.dtype == np.uint32 and rows.shape == (n_pixels + 1, 32)  # 2 blocks of 512
    bits = unpack(refs)[:, :n_pixels]  # (n_ref, n_pixels)
    want = np.zeros((n_pixels + 1, 32), np.uint64)
    for r in range(700):
        for p in np.flatnonzero(bits[r]):
            want[p, r // 32] |= np.uint64(1) << np.uint64(r % 32)
    np.testing.assert_array_equal(rows, want.astype(np.uint32))
    assert not rows[n_pixels].any()
    np.testing.assert_array_equal(index.popcounts, bits.sum(1))
    # per block, popcounts are stored in position order: [q, j, l] with q = 16 h + 4 y + s
    # holds reference 32 (16 j + l) + 4 (2 y + h) + s of the block
    for b, block_pops in enumerate(index.block_popcounts):
        block_pops = np.asarray(block_pops)
        assert block_pops.shape == (32, 1, 16)
        for q in range(32):
            h, y, s = q // 16, (q // 4) % 4, q % 4
            for lane in range(16):
                r = 512 * b + 32 * lane + 4 * (2 * y + h) + s
                want_pop = bits[r].sum() if r < 700 else 0
                assert block_pops[q, 0, lane] == want_pop


@pytest.mark.parametrize(("n_ref", "ref_chunk"), [(1700, 2048), (1300, 1024)])
def test_build_in_parts_fills_the_device_block_in_place(monkeypatch, n_ref, ref_chunk):
    """Blocks built from several parts (the last one partial), written into the device
    block in place, hold exactly the bit-rows, and no host copy of them is kept."""
    monkeypatch.setattr(transposed, "_BUILD_BLOCK", 512)  # 512 references per part
    rng = np.random.default_rng(9)
    refs = random_frames(rng, n_ref, 0.05, shape=SMALL)
    n_pixels = SMALL[0] * SMALL[1]
    index = build_transposed_index(refs, frame_size=SMALL[::-1], ref_chunk=ref_chunk)
    assert all(isinstance(b, jax.Array) for b in index.blocks)
    host = [v for v in vars(index).values() if isinstance(v, np.ndarray)]
    assert [a.nbytes for a in host] == [4 * len(index.blocks) * index.chunk]  # popcounts only
    bits = unpack(refs)[:, :n_pixels].astype(bool)  # (n_ref, n_pixels)
    padded = np.zeros((index.chunk * len(index.blocks), n_pixels), bool)
    padded[:n_ref] = bits
    weights = np.uint64(1) << np.arange(32, dtype=np.uint64)
    want = (padded.T.reshape(n_pixels, -1, 32) * weights).sum(-1, dtype=np.uint64)
    rows = np.asarray(index.rows)
    np.testing.assert_array_equal(rows[:n_pixels], want.astype(np.uint32))
    assert not rows[n_pixels].any()
    queries = random_frames(rng, 4, 0.05, shape=SMALL)
    check(queries, refs, index, rac=True, dense=False)


def test_no_recompilation_in_the_same_bucket():
    rng = np.random.default_rng(5)
    n_pixels = SHAPE[0] * SHAPE[1]
    refs = random_frames(rng, 100, 0.01)
    index = build_transposed_index(refs, frame_size=FRAME_SIZE)
    first = pack_frames(sparse_queries(rng, [20, 25], n_pixels).reshape(-1, *SHAPE))
    second = pack_frames(sparse_queries(rng, [17, 30], n_pixels).reshape(-1, *SHAPE))
    transposed_match(first, index)
    before = transposed_kernels._TRACE_COUNT["match"]
    idx, _ = transposed_match(second, index)
    assert transposed_kernels._TRACE_COUNT["match"] == before
    np.testing.assert_array_equal(np.asarray(idx), reference_top1(second, refs, rac=True)[0])


def test_validation_errors():
    rng = np.random.default_rng(6)
    refs = random_frames(rng, 10, 0.1)
    index = TransposedIndex.build(refs, frame_size=FRAME_SIZE)
    with pytest.raises(TypeError, match="uint32"):
        build_transposed_index(refs.astype(np.int64))
    with pytest.raises(ValueError, match="empty"):
        build_transposed_index(np.zeros((0, 121), np.uint32))
    with pytest.raises(ValueError, match="shape"):
        build_transposed_index(refs[0])
    with pytest.raises(ValueError, match="need 124"):
        build_transposed_index(refs, frame_size=(86, 45 + 1))
    with pytest.raises(ValueError, match="ref_chunk"):
        build_transposed_index(refs, ref_chunk=48)
    with pytest.raises(ValueError, match="ref_chunk must be a power of two >= 512"):
        build_transposed_index(refs, ref_chunk=256)
    bad = refs.copy()
    bad[0, -1] |= np.uint32(1 << 31)  # 3,870 px: bits past 3,870 of word 120 are padding
    with pytest.raises(ValueError, match="padding bits"):
        build_transposed_index(bad, frame_size=FRAME_SIZE)
    with pytest.raises(ValueError, match="past pixel"):
        transposed_match(bad[:1], index)
    with pytest.raises(TypeError, match="uint32"):
        transposed_match(refs.astype(np.float32), index)
    with pytest.raises(ValueError, match="words per frame"):
        transposed_match(refs[:, :100], index)
    with pytest.raises(TypeError, match="TransposedIndex"):
        transposed_match(refs, refs)
    with pytest.raises(ValueError, match="query_batch"):
        transposed_match(refs, index, query_batch=0)
    with pytest.raises(TypeError, match="host_ranking"):
        transposed_match(refs, index, host_ranking="yes")


def test_host_ranking_needs_a_cpu_index(monkeypatch):
    rng = np.random.default_rng(6)
    refs = random_frames(rng, 10, 0.1)
    index = build_transposed_index(refs, frame_size=FRAME_SIZE)
    monkeypatch.setattr(transposed, "on_cpu", lambda array: False)  # as if on a GPU
    with pytest.raises(ValueError, match="host_ranking=True needs an index on CPU"):
        transposed_match(refs, index, host_ranking=True)


def test_full_resolution_frames_use_the_two_limb_comparison():
    # 346x260 = 89,960 pixels (2,812 words): S * M overflows int32, the 2-limb path ranks
    shape = (260, 346)
    rng = np.random.default_rng(12)
    refs = random_frames(rng, 600, 0.0004, shape)  # ~36 active pixels, 2 blocks of 512
    refs[[7, 550]] = refs[300]  # ties across blocks
    index = build_transposed_index(refs, frame_size=shape[::-1], ref_chunk=512)
    assert index.n_pixels > ranking.SMALL_PRODUCTS and len(index.blocks) == 2
    queries = np.concatenate([random_frames(rng, 3, 0.0004, shape), refs[[300]]])
    for rac in (True, False):
        check(queries, refs, index, rac=rac, dense=False)
    assert int(np.asarray(transposed_match(refs[[300]], index)[0])[0]) == 7


def test_a_batch_is_one_program_and_exact_across_buckets():
    # the default batching: consecutive queries of several buckets share one compiled call
    # (padded to the largest bucket); the vectorised host ranking gives the reference
    rng = np.random.default_rng(11)
    n_pixels = SHAPE[0] * SHAPE[1]
    refs = random_frames(rng, 900, 0.004)
    refs[300:340] = refs[7]  # ties over several segments
    index = build_transposed_index(refs, frame_size=FRAME_SIZE)
    assert transposed.batch_size(index) == transposed.MAX_BATCH  # small block: full batches
    ks = [3, 14, 16, 40, 1, 29, 7, 0, 5]
    queries = pack_frames(sparse_queries(rng, ks, n_pixels).reshape(-1, *SHAPE))
    queries[1] = refs[7]
    calls = []
    real = transposed.filter_kernel

    def counting(*args, **kw):
        calls.append(args[1].shape)
        return real(*args, **kw)

    with unittest.mock.patch.object(transposed, "filter_kernel", counting):
        for rac in (True, False):
            idx, score = transposed_match(queries, index, rac=rac)
            want = reference_top1(queries, refs, rac=rac)
            np.testing.assert_array_equal(np.asarray(idx), want[0])
            np.testing.assert_array_equal(np.asarray(score), want[1])
    assert calls == [(16, 45), (16, 45)]  # 9 queries padded to 16, rows to bucket(40)
    # the earlier grouping by bucket is still there on request: one call per bucket group
    calls.clear()
    with unittest.mock.patch.object(transposed, "filter_kernel", counting):
        transposed_match(queries, index, query_batch=64)
    assert len(calls) == len({transposed_kernels.bucket(k) for k in ks})


def test_batch_size_follows_the_block_size():
    # queries x block references per call stay within BATCH_REFS (large blocks: one query)
    class Fake:
        def __init__(self, chunk):
            self.chunk = chunk

    assert transposed.batch_size(Fake(1 << 21)) == 1
    assert transposed.batch_size(Fake(1 << 18)) == 8
    assert transposed.batch_size(Fake(512)) == transposed.MAX_BATCH
    assert transposed.batch_shapes(Fake(512)) == (1, 8, 16, 32, 64)
    assert transposed.batch_shapes(Fake(512), 9) == (1, 8, 16)
    assert transposed.batch_shapes(Fake(1 << 21)) == (1,)
    assert transposed.batch_shapes(Fake(1 << 19)) == (1, 4)


def test_batch_best_against_a_direct_count():
    rng = np.random.default_rng(12)
    n_pixels = 64
    rows = rng.integers(0, 1 << 32, (n_pixels + 1, 3, 16), dtype=np.uint32)
    rows[n_pixels] = 0
    bits = np.unpackbits(rows.reshape(n_pixels + 1, -1).view(np.uint8), axis=1, bitorder="little")
    pops = rng.integers(0, 80, 3 * 512).astype(np.int32)
    ids = np.full((3, 15), n_pixels, np.int32)
    ids[0, :5] = [1, 4, 9, 30, 63]
    ids[1, :2] = [2, 3]
    q_pop = np.array([5, 2, 0])
    for piece in (16, 2):
        n_pieces = 48 // piece
        qi = np.array([0, 0, 1])
        si = np.array([0, n_pieces - 1, 1])
        for rac in (True, False):
            s, m, i = transposed.batch_best(rows, ids, q_pop, qi, si, pops, rac=rac, piece=piece)
            for q in (0, 1):  # the best over the listed pieces, by exact fractions
                refs = np.concatenate([np.arange(32 * piece) + 32 * piece * g for g in si[qi == q]])
                S = bits[ids[q, : q_pop[q]]][:, refs].sum(0)
                M = np.maximum(pops[refs], max(q_pop[q], 1)) if rac else np.ones_like(S)
                best = max(
                    range(len(refs)), key=lambda r: (Fraction(int(S[r]), int(M[r])), -refs[r])
                )
                assert (s[q], m[q], i[q]) == (S[best], M[best], refs[best])
            assert (s[2], m[2], i[2]) == (0, 1, 0)  # no candidate: index 0
