"""One set of input rules for every layout: padding bits, flag/int types, frame sizes."""

import dataclasses

import numpy as np
import pytest
from reference import reference_match

import flash_jax as fj
from flash_jax import FrameConfig, ReferenceDatabase, pack_frames

W, H = 86, 65  # 5,590 pixels: 175 words, 10 padding bits in the last word
LAYOUTS = ("dense", "transposed", "auto")


@pytest.fixture(scope="module")
def db():
    rng = np.random.default_rng(3)
    packed = pack_frames(rng.random((600, H, W)) < 0.01)
    return ReferenceDatabase(
        packed=packed,
        popcounts=np.bitwise_count(packed).sum(1),
        times_us=np.arange(600.0),
        config=FrameConfig(frame_size=(W, H)),
    )


def _other_frames(rng, n, size, *, last_row):
    """``n`` packed ``size`` frames; with ``last_row``, one pixel of the last row is set."""
    w, h = size
    frames = rng.random((n, h, w)) < 0.01
    if last_row:
        frames[:, -1, -1] = True
    return pack_frames(frames)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_padding_bits_are_refused_by_every_layout(db, layout):
    # a bit past pixel 5,590 is not a pixel of an 86x65 frame: every layout says so
    queries = db.packed[:3].copy()
    queries[1, -1] |= np.uint32(1 << 31)
    with pytest.raises(ValueError, match="padding bits set past pixel 5590"):
        db.index(layout=layout).search(queries)
    with pytest.raises(ValueError, match="padding bits"):
        db.index(layout=layout).search(queries)


def test_an_index_without_frame_size_counts_every_bit(db):
    # without a frame size every bit is a pixel: the same queries are searched, exactly
    queries = db.packed[:3].copy()
    queries[1, -1] |= np.uint32(1 << 31)
    want = reference_match(queries, db.packed, rac=True, k=1)[0][:, 0]
    for index in (fj.DenseIndex.build(db.packed), fj.TransposedIndex.build(db.packed)):
        idx, _ = index.search(queries)
        np.testing.assert_array_equal(np.asarray(idx), want)
    bad = db.packed.copy()
    bad[5, -1] |= np.uint32(1 << 30)
    for cls in (fj.DenseIndex, fj.TransposedIndex, fj.HybridIndex):
        with pytest.raises(ValueError, match="padding bits"):
            cls.build(bad, frame_size=(W, H))


def test_frames_of_another_size_with_the_same_word_count(db):
    # 80x70 = 5,600 pixels also packs to 175 words
    rng = np.random.default_rng(4)
    caught = _other_frames(rng, 2, (80, 70), last_row=True)  # pixel 5,599: a padding bit here
    for layout in LAYOUTS:
        with pytest.raises(ValueError, match="padding bits"):
            db.index(layout=layout).search(caught)
        with pytest.raises(ValueError, match=r"80x70 .*86x65"):
            fj.check_query_frame_size(db.index(layout=layout), (80, 70))
    with pytest.raises(ValueError, match=r"80x70 .*86x65"):
        db.check_compatible(dataclasses.replace(db.config, frame_size=(80, 70)))
    # what a raw array cannot tell: 80x70 frames whose last 10 pixels are off look exactly
    # like 86x65 frames (documented in flash_jax.search.checks); stating the size catches it
    hidden = _other_frames(rng, 2, (80, 70), last_row=False)
    assert not np.any(hidden[:, -1] >> np.uint32(22))
    idx, _ = db.index(layout="dense").search(hidden)
    assert idx.shape == (2,)
    with pytest.raises(ValueError, match=r"80x70"):
        fj.check_query_frame_size(db.index(layout="dense"), (80, 70))


@pytest.mark.parametrize(
    "call",
    [
        lambda db, q: fj.flash_match(q, db.packed, rac="no"),
        lambda db, q: fj.flash_match(q, db.index(layout="dense"), rac=1),
        lambda db, q: fj.transposed_match(q, db.index(layout="transposed"), rac="no"),
        lambda db, q: db.index(layout="auto").search(q, rac=None),
        lambda db, q: db.index(layout="transposed").search(q, rac="False"),
        lambda db, q: db.index(layout="dense").search(q, rac="no"),
        lambda db, q: fj.sharded_match(q, fj.shard_refs(db.packed), rac="no"),
        lambda db, q: fj.ShardedIndex.build(db.packed).search(q, rac="no"),
    ],
    ids=[
        "flash",
        "flash-int",
        "transposed",
        "hybrid",
        "transposed-index",
        "db",
        "sharded",
        "sharded-index",
    ],  # fmt: skip
)
def test_rac_must_be_a_bool(db, call):
    with pytest.raises(TypeError, match="rac must be True or False, got 'no'|rac must be"):
        call(db, db.packed[:2])


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda db, q: fj.flash_match(q, db.packed, k=1.5), "k"),
        (lambda db, q: fj.flash_match(q, db.packed, k=True), "k"),
        (lambda db, q: fj.flash_match(q, db.packed, query_batch=2.0), "query_batch"),
        (lambda db, q: db.index(layout="dense").search(q, k="3"), "k"),
        (lambda db, q: db.index(layout="transposed").search(q, k=2.0), "k"),
        (lambda db, q: fj.TransposedIndex.build(db.packed, query_batch=True), "query_batch"),
        (lambda db, q: fj.HybridIndex.build(db.packed, query_batch=1.0), "query_batch"),
        (lambda db, q: fj.prepare_refs(db.packed, ref_chunk=512.0), "ref_chunk"),
    ],
)
def test_integer_options_must_be_integers(db, call, name):
    with pytest.raises(TypeError, match=name):
        call(db, db.packed[:2])
