"""Tests for flash_jax.methods: the registry and the uniform match interface."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from flash_jax import DenseIndex, FrameConfig, ReferenceDatabase
from flash_jax.bits import pack_frames
from flash_jax.methods import METHODS, CountMethod, FlashMethod, get_method
from flash_jax.search import count

H, W = 16, 20  # 320 pixels: room for 150 selected pixels


def flash_reference(queries, refs, *, rac, k):
    """Rank by the exact fraction S / max(|R|, |Q|, 1) (or S); ties -> lowest index."""
    out = []
    for q in queries:
        qa = int(q.sum())
        keys = []
        for r in refs:
            s = int((q & r).sum())
            keys.append(Fraction(s, max(int(r.sum()), qa, 1)) if rac else Fraction(s))
        out.append(sorted(range(len(refs)), key=lambda i: (-keys[i], i))[:k])
    return np.asarray(out)


def frames_for(method, counts):
    return pack_frames(counts > 0) if method.frames == "binary" else counts


@pytest.mark.parametrize("name", list(METHODS))
def test_registry_round_trip(name):
    rng = np.random.default_rng(0)
    counts = np.where(rng.random((30, H, W)) < 0.2, rng.integers(1, 5, (30, H, W)), 0)
    counts = counts.astype(np.uint8)
    method = get_method(name) if "mean" not in name else get_method(name, exclusion_radius=1.0)
    assert method.name == name and method.frames in ("binary", "count")
    assert method.higher_is_better == (method.frames == "binary")
    db = method.prepare(frames_for(method, counts))
    queries = frames_for(method, counts[[4, 17, 29]])
    idx, scores = method.match(db, queries)
    assert idx.shape == (3,) and scores.shape == (3,)
    np.testing.assert_array_equal(np.asarray(idx), [4, 17, 29])  # a frame matches itself
    top = method.match(db, queries, k=2)
    assert top.indices.shape == (3, 2) and top.scores.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(top.indices[:, 0]), np.asarray(idx))
    if isinstance(method, CountMethod) and method.selection != "all":
        assert db.pixels.xy.shape == (150, 2)
        again = method.prepare(counts)
        np.testing.assert_array_equal(db.pixels.flat_index, again.pixels.flat_index)


@pytest.mark.parametrize("rac", [False, True], ids=["flash-norac", "flash"])
def test_flash_matches_fraction_reference(rac):
    rng = np.random.default_rng(1)
    refs = rng.random((41, H, W)) < rng.random((41, 1, 1)) * 0.5
    refs[30] = refs[2]
    queries = np.concatenate([rng.random((6, H, W)) < 0.1, np.zeros((1, H, W), bool)])
    method = get_method("flash" if rac else "flash-norac", ref_chunk=16)
    db = method.prepare(pack_frames(refs))
    idx, _ = method.match(db, pack_frames(queries), k=2)
    np.testing.assert_array_equal(np.asarray(idx), flash_reference(queries, refs, rac=rac, k=2))


def binary_with(active):
    f = np.zeros((H, W), bool)
    f.reshape(-1)[:active] = True
    return f


@pytest.mark.parametrize(
    ("r_active", "score"),
    [(4, 4.0), (5, 4 * 4 / 5), (0, 0.0), (320, 4 * 4 / 320)],
    ids=["R==Q", "R==Q+1", "R=0", "R=all"],
)
def test_flash_rac_boundaries(r_active, score):
    q = binary_with(4)
    db = METHODS["flash"].prepare(pack_frames(binary_with(r_active)[None]))
    _, s = METHODS["flash"].match(db, pack_frames(q[None]))
    assert float(s[0]) == pytest.approx(score, rel=1e-6)


def test_aliasing_active_reference_wins_only_without_rac():
    q = binary_with(6)
    true_ref = binary_with(5)  # S = 5, |R| = 5
    alias = np.ones((H, W), bool)  # S = 6, |R| = 320
    packed = pack_frames(np.stack([alias, true_ref]))
    for name, want in [("flash-norac", 0), ("flash", 1)]:
        method = METHODS[name]
        idx, _ = method.match(method.prepare(packed), pack_frames(q[None]))
        assert int(idx[0]) == want, name
    qc = (q * 2).astype(np.uint8)
    true_c = (true_ref * 2).astype(np.uint8)  # D = 2 (pixel 5 missing), |R| = |Q| - 1
    alias_c = np.full((H, W), 2, np.uint8)
    alias_c.reshape(-1)[0] = 1  # D = 1, |R| = 320
    counts = np.stack([alias_c, true_c])
    for name, want in [("zoom-norac", 0), ("zoom", 1)]:
        method = METHODS[name]
        idx, _ = method.match(method.prepare(counts), qc[None])
        assert int(idx[0]) == want, name


def test_second_call_does_not_recompile():
    rng = np.random.default_rng(2)
    method = get_method("randpix-sad", n_pixels=20)
    db = method.prepare(rng.integers(0, 3, (12, H, W), dtype=np.uint8))
    method.match(db, rng.integers(0, 3, (5, H, W), dtype=np.uint8))
    before = count.compile_count()
    method.match(db, rng.integers(0, 3, (5, H, W), dtype=np.uint8))
    assert count.compile_count() == before


def test_options_are_keyword_only_and_validated():
    assert get_method("randpix-sad", n_pixels=12, seed=3).n_pixels == 12
    with pytest.raises(ValueError, match="unknown method"):
        get_method("netvlad")
    with pytest.raises(TypeError, match="no option"):
        get_method("sad", n_pixel=3)
    with pytest.raises(TypeError):
        FlashMethod("flash")  # keyword-only
    with pytest.raises(ValueError, match="rac applies"):
        get_method("sad", rac=True)
    with pytest.raises(ValueError, match="exceeds"):
        get_method("sparse-event-vpr", n_pixels=321).prepare(np.zeros((3, H, W), np.uint8))


def test_wrong_frames_are_refused_clearly():
    counts = np.zeros((3, H, W), np.uint8)
    with pytest.raises(TypeError, match="packed binary"):
        METHODS["flash"].prepare(counts)
    with pytest.raises(TypeError, match="uint8 or uint16"):
        METHODS["sad"].prepare(pack_frames(counts > 0))
    db = METHODS["sad"].prepare(counts)
    with pytest.raises(ValueError, match=r"10x8 .*20x16"):
        METHODS["sad"].match(db, np.zeros((1, 8, 10), np.uint8))
    with pytest.raises(TypeError, match="prepared by 'sad'"):
        METHODS["randpix-sad"].match(db, counts)
    fdb = METHODS["flash"].prepare(pack_frames(counts > 0))
    with pytest.raises(ValueError, match="words"):
        METHODS["flash"].match(fdb, pack_frames(np.zeros((1, 8, 10), bool)))


def test_flash_methods_search_a_reference_database_index():
    rng = np.random.default_rng(4)
    refs = rng.random((37, H, W)) < rng.random((37, 1, 1)) * 0.4
    queries = rng.random((5, H, W)) < 0.15
    config = FrameConfig(sensor_size=(W, H), frame_size=(W, H), window_us=100)
    database = ReferenceDatabase.from_frames(
        pack_frames(refs), np.arange(37) * 100.0, config=config
    )
    a = METHODS["flash"].prepare(database)
    b = METHODS["flash-norac"].prepare(database)
    assert isinstance(a, DenseIndex)
    assert a is b is database.index(layout="dense")  # built once, shared
    assert METHODS["flash"].prepare(pack_frames(refs)) is not a
    for method, db, rac in ((METHODS["flash"], a, True), (METHODS["flash-norac"], b, False)):
        idx, scores = method.match(db, pack_frames(queries), k=3)
        np.testing.assert_array_equal(np.asarray(idx), flash_reference(queries, refs, rac=rac, k=3))
        idx_p, scores_p = method.match(method.prepare(pack_frames(refs)), pack_frames(queries), k=3)
        np.testing.assert_array_equal(np.asarray(idx), np.asarray(idx_p))
        np.testing.assert_array_equal(np.asarray(scores), np.asarray(scores_p))
    # an explicit ref_chunk builds an index of its own (not the database's), same answers
    own = get_method("flash", ref_chunk=16).prepare(database)
    assert own is not a and own.chunk == 16
    idx, _ = METHODS["flash"].match(own, pack_frames(queries))
    np.testing.assert_array_equal(
        np.asarray(idx), flash_reference(queries, refs, rac=True, k=1)[:, 0]
    )


@pytest.mark.parametrize("layout", ["transposed", "auto"])
@pytest.mark.parametrize("name", ["flash", "flash-norac"])
def test_flash_layout_option_builds_that_index_with_the_same_answers(layout, name):
    from flash_jax.search import HybridIndex, TransposedIndex

    rng = np.random.default_rng(11)
    refs = rng.random((41, H, W)) < rng.random((41, 1, 1)) * 0.3
    refs[30] = refs[4]  # a tie: 4 wins
    queries = rng.random((6, H, W)) < 0.1
    queries[0] = refs[4]
    queries[5] = False  # an empty query: reference 0
    config = FrameConfig(sensor_size=(W, H), frame_size=(W, H), window_us=100)
    times = np.arange(41) * 100.0
    database = ReferenceDatabase.from_frames(pack_frames(refs), times, config=config)
    method = get_method(name, layout=layout)
    kind = TransposedIndex if layout == "transposed" else HybridIndex
    for source in (database, pack_frames(refs)):
        index = method.prepare(source)
        assert isinstance(index, kind)
        for k in (None, 3):
            idx, _ = method.match(index, pack_frames(queries), k=k)
            want = flash_reference(queries, refs, rac=method.rac, k=1 if k is None else k)
            np.testing.assert_array_equal(np.asarray(idx), want[:, 0] if k is None else want)
    assert method.prepare(database) is database.index(layout=layout)  # the database's own
    with pytest.raises(ValueError, match="layout must be one of"):
        get_method(name, layout="sideways")
