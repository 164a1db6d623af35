"""flash_jax.search.pruned against the independent Fraction reference (tests/reference.py)."""

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference import reference_match, reference_top1

from flash_jax.bits import pack_frames
from flash_jax.search import Rates, flash_match
from flash_jax.search.pruned import PrunedIndex

SHAPE = (10, 20)  # (H, W): 200 px, 7 words
FRAME_SIZE = (20, 10)
# fixed costs, so that what is pruned does not depend on this machine's calibration
PRUNE = dataclasses.replace(
    Rates(3e-10, 7e-10, 8e-10, 4e-4, 8e-8, "cpu").model(n_words=7),
    host_recount=0.0,  # recounting survivors is free: every query is pruned
)
ROUTE = dataclasses.replace(PRUNE, host_recount=float("inf"))  # every query to the full index


def places(rng, n_places, per_place, density=0.08, noise=0.01):
    """Place-structured references: each place a pattern, its references noisy copies."""
    base = rng.random((n_places, *SHAPE)) < density
    frames = np.repeat(base, per_place, axis=0)
    frames ^= rng.random(frames.shape) < noise
    return pack_frames(frames), base


@pytest.fixture(scope="module")
def structured():
    rng = np.random.default_rng(0)
    refs, base = places(rng, 12, 40)  # 480 references
    queries = pack_frames(base[[3, 7, 0, 11]] ^ (rng.random((4, *SHAPE)) < 0.01))
    extra = np.stack([np.zeros(7, np.uint32), refs[100], refs[479]])  # empty, exact copies
    return refs, np.concatenate([queries, extra])


@pytest.mark.parametrize("rac", [True, False], ids=["rac", "no-rac"])
@pytest.mark.parametrize("group", [32, 64, 128])
def test_pruned_matches_the_fraction_reference(structured, rac, group):
    refs, queries = structured
    index = PrunedIndex.build(refs, frame_size=FRAME_SIZE, group=group, cost_model=PRUNE)
    want = reference_top1(queries, refs, rac=rac)
    idx, score = index.search(queries, rac=rac)
    np.testing.assert_array_equal(np.asarray(idx), want[0])
    np.testing.assert_array_equal(np.asarray(score), want[1])
    kept, routed = index.survivors(queries, rac=rac)
    assert not routed.any()
    # the bounds prune: a distinctive query keeps at most the groups its place's 40
    # consecutive references span (3 at most), never all of them
    assert np.all(kept[:4] <= 3) and np.all(kept[:4] < index.n_groups), (kept, index.n_groups)
    assert kept[4] == 0  # the empty query overlaps nothing


@pytest.mark.parametrize("rac", [True, False], ids=["rac", "no-rac"])
def test_routed_queries_give_the_same_answer(structured, rac):
    refs, queries = structured
    index = PrunedIndex.build(refs, frame_size=FRAME_SIZE, cost_model=ROUTE)
    _, routed = index.survivors(queries, rac=rac)
    assert routed[[0, 1, 2, 3, 5, 6]].all()  # every query that overlaps something
    want = reference_top1(queries, refs, rac=rac)
    idx, score = index.search(queries, rac=rac)
    np.testing.assert_array_equal(np.asarray(idx), want[0])
    np.testing.assert_array_equal(np.asarray(score), want[1])


@pytest.mark.parametrize("rac", [True, False], ids=["rac", "no-rac"])
def test_ties_over_duplicated_references_go_to_the_lowest_index(rac):
    rng = np.random.default_rng(1)
    refs, base = places(rng, 4, 64, noise=0.0)  # each place: 64 identical references
    refs = np.concatenate([refs[64:], refs[:64]])  # place 0's copies last (192..255)
    queries = pack_frames(base)
    index = PrunedIndex.build(refs, frame_size=FRAME_SIZE, group=32, cost_model=PRUNE)
    idx, _ = index.search(queries, rac=rac)
    want = reference_top1(queries, refs, rac=rac)[0]
    np.testing.assert_array_equal(np.asarray(idx), want)
    assert int(np.asarray(idx)[0]) == 192  # the first of the 64 tied copies


def test_all_zero_database_and_empty_queries_give_index_0():
    refs = np.zeros((300, 7), np.uint32)
    rng = np.random.default_rng(2)
    queries = pack_frames(rng.random((3, *SHAPE)) < 0.1)
    index = PrunedIndex.build(refs, frame_size=FRAME_SIZE, cost_model=PRUNE)
    for rac in (True, False):
        idx, score = index.search(queries, rac=rac)
        np.testing.assert_array_equal(np.asarray(idx), [0, 0, 0])
        np.testing.assert_array_equal(np.asarray(score), [0, 0, 0])
    idx, score = index.search(np.zeros((0, 7), np.uint32))
    assert idx.shape == (0,) and score.shape == (0,)


@pytest.mark.parametrize("k", [1, 3])
def test_ranked_and_top_k_follow_the_reference(structured, k):
    refs, queries = structured
    index = PrunedIndex.build(refs, frame_size=FRAME_SIZE, cost_model=PRUNE)
    want_idx, want_s, want_m, _ = reference_match(queries, refs, rac=True, k=k)
    s, m, idx = index.ranked(queries, k=k, rac=True)
    np.testing.assert_array_equal(idx, want_idx)
    np.testing.assert_array_equal(s, want_s)
    # M of a winner with S = 0 is a placeholder (1) in the transposed layouts: compare it
    # where it sets the score
    np.testing.assert_array_equal(m[want_s > 0], want_m[want_s > 0])
    if k > 1:  # top-k: routed to the full index's ranking, as flash_match returns it
        got = index.search(queries, k=k)
        want = flash_match(queries, refs, k=k)
        np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))


def test_several_blocks_of_the_full_index():
    rng = np.random.default_rng(3)
    refs, base = places(rng, 10, 150)  # 1,500 references in blocks of 512
    queries = pack_frames(base[[0, 4, 9]] ^ (rng.random((3, *SHAPE)) < 0.01))
    queries = np.concatenate([queries, refs[[511, 512, 1499]]])
    index = PrunedIndex.build(
        refs, frame_size=FRAME_SIZE, group=64, ref_chunk=512, cost_model=PRUNE
    )
    assert len(index.full.blocks) == 3
    for rac in (True, False):
        np.testing.assert_array_equal(
            np.asarray(index.search(queries, rac=rac)[0]),
            reference_top1(queries, refs, rac=rac)[0],
        )


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    n_refs=st.integers(1, 200),
    density=st.sampled_from([0.0, 0.02, 0.1, 0.5]),
    dup=st.booleans(),
    rac=st.booleans(),
)
def test_property_exact_on_random_databases(seed, n_refs, density, dup, rac):
    rng = np.random.default_rng(seed)
    frames = rng.random((n_refs, *SHAPE)) < density
    if dup and n_refs > 2:  # duplicated references: ties across groups
        frames[rng.integers(0, n_refs, n_refs // 2)] = frames[0]
    refs = pack_frames(frames)
    queries = pack_frames(rng.random((5, *SHAPE)) < max(density, 0.02))
    queries[0] = refs[rng.integers(0, n_refs)]
    index = PrunedIndex.build(refs, frame_size=FRAME_SIZE, group=32, cost_model=PRUNE)
    idx, score = index.search(queries, rac=rac)
    want = reference_top1(queries, refs, rac=rac)
    np.testing.assert_array_equal(np.asarray(idx), want[0])
    np.testing.assert_array_equal(np.asarray(score), want[1])


def test_bad_input_is_named():
    refs = np.zeros((10, 7), np.uint32)
    with pytest.raises(ValueError, match="group"):
        PrunedIndex.build(refs, group=48)
    with pytest.raises(TypeError, match="cost_model"):
        PrunedIndex.build(refs, cost_model="fast")
    index = PrunedIndex.build(refs, frame_size=FRAME_SIZE)
    with pytest.raises(ValueError, match="words"):
        index.search(np.zeros((2, 5), np.uint32))
    with pytest.raises(TypeError, match="uint32"):
        index.search(np.zeros((2, 7), np.int64))
    with pytest.raises(ValueError, match="k"):
        index.ranked(np.zeros((2, 7), np.uint32), k=11, rac=True)


def test_the_one_index_interface_and_exports():
    import inspect

    import flash_jax

    assert flash_jax.PrunedIndex is flash_jax.search.PrunedIndex is PrunedIndex
    build = inspect.signature(PrunedIndex.build).parameters
    assert list(build)[:1] == ["packed_refs"]
    assert build["frame_size"].kind is inspect.Parameter.KEYWORD_ONLY
    search = inspect.signature(PrunedIndex.search).parameters
    assert list(search) == ["self", "queries", "k", "rac"]  # the index contract
    for name, default in (("k", None), ("rac", True)):
        assert (
            search[name].kind is inspect.Parameter.KEYWORD_ONLY and search[name].default is default
        )
