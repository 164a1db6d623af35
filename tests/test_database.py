"""ReferenceDatabase: building, subsampling, querying, HDF5 round trip and bad files."""

import os
from fractions import Fraction

import h5py
import numpy as np
import pytest

from flash_jax import (
    FrameConfig,
    Positions,
    ReferenceDatabase,
    binary_frames,
    make_events,
    pack_frames,
)
from flash_jax.database import DATABASE_FORMAT_VERSION


def _random_events(seed=0, n=4000, span_us=20_000, sensor=(346, 260)):
    rng = np.random.default_rng(seed)
    return make_events(
        np.sort(rng.integers(0, span_us, n)),
        rng.integers(0, sensor[0], n),
        rng.integers(0, sensor[1], n),
        rng.integers(0, 2, n),
        sensor_size=sensor,
    )


@pytest.fixture
def db():
    events = _random_events()
    positions = Positions(times_us=np.array([0.0, 20_000.0]), values=[[0.0], [20.0]], kind="metres")
    return ReferenceDatabase.from_events(
        events, "15.625us", positions=positions, metadata={"source": "test"}
    )


def test_from_events_matches_binary_frames(db):
    events = _random_events()
    frames, starts = binary_frames(events, Fraction(125, 8))
    np.testing.assert_array_equal(db.packed, pack_frames(frames))
    np.testing.assert_array_equal(db.popcounts, frames.reshape(len(frames), -1).sum(1))
    np.testing.assert_array_equal(db.times_us, starts)
    # positions are sampled at the window starts: 1 m per ms along the route
    np.testing.assert_allclose(db.positions[:, 0], starts / 1000.0)
    assert db.config.window_us == Fraction(125, 8)
    assert len(db) == len(frames)


def test_subsample_keeps_every_step_th(db):
    sub = db.subsample(4)
    np.testing.assert_array_equal(sub.packed, db.packed[::4])
    np.testing.assert_array_equal(sub.times_us, db.times_us[::4])
    np.testing.assert_array_equal(sub.positions, db.positions[::4])
    assert sub.metadata["subsample_step"] == 4
    assert sub.subsample(2).metadata["subsample_step"] == 8
    with pytest.raises(ValueError, match="step"):
        db.subsample(0)


def test_match_finds_itself_and_equals_flash_scores(db):
    # every non-empty reference frame, queried with itself, scores |R| (the maximum possible);
    # the kernel returns the lowest index among equal scorers
    from flash_jax import flash_scores

    queries = db.packed[:50]
    idx, score = db.match(queries)
    full = flash_scores(queries, db.packed)
    best = full.max(axis=1)
    expected = np.argmax(full == best[:, None], axis=1)  # lowest index of the maximum
    np.testing.assert_array_equal(idx, expected)
    np.testing.assert_allclose(score, best.astype(np.float32))


@pytest.mark.parametrize("layout", ["transposed", "auto"])
def test_every_layout_matches_like_the_kernel(db, layout):
    from flash_jax import flash_scores

    queries = np.concatenate([db.packed[:20], db.packed[-5:] | db.packed[:5]])
    for rac in (True, False):
        idx, score = db.match(queries, rac=rac, layout=layout)
        full = flash_scores(queries, db.packed, rac=rac)
        best = full.max(axis=1)
        np.testing.assert_array_equal(idx, np.argmax(full == best[:, None], axis=1))
        want_idx, want_score = db.match(queries, rac=rac)
        np.testing.assert_array_equal(idx, want_idx)
        np.testing.assert_array_equal(score, want_score)
    assert db.transposed() is db.transposed()  # built once
    with pytest.raises(ValueError, match="layout"):
        db.match(queries, layout="bitsliced")


def test_match_events_uses_the_database_config(db):
    events = _random_events(seed=1)
    idx, score, starts = db.match_events(events)
    packed, starts2 = db.query_frames(events)
    idx2, _ = db.match(packed)
    np.testing.assert_array_equal(idx, idx2)
    np.testing.assert_array_equal(starts, starts2)


def test_query_with_other_frame_size_names_both_sizes(db):
    other = np.zeros((3, 32), np.uint32)
    with pytest.raises(ValueError, match="86x65"):
        db.match(other)
    with pytest.raises(ValueError, match=r"43x32.*86x65"):
        db.match(np.zeros((3, 175), np.uint32), frame_size=(43, 32))
    with pytest.raises(ValueError, match=r"173x130.*86x65"):
        db.check_compatible(FrameConfig(frame_size=(173, 130)))


def test_hdf5_round_trip_is_bit_exact(db, tmp_path):
    path = db.save(tmp_path / "db.h5")
    loaded = ReferenceDatabase.load(path)
    np.testing.assert_array_equal(loaded.packed, db.packed)
    np.testing.assert_array_equal(loaded.popcounts, db.popcounts)
    np.testing.assert_array_equal(loaded.times_us, db.times_us)  # float64, bit-exact
    np.testing.assert_array_equal(loaded.positions, db.positions)
    assert loaded.position_kind == "metres"
    assert loaded.config == db.config
    assert loaded.metadata == {"source": "test"}
    assert [p.name for p in tmp_path.iterdir()] == ["db.h5"]  # no temp debris


def test_save_is_atomic_on_failure(db, tmp_path, monkeypatch):
    path = db.save(tmp_path / "db.h5")
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(h5py.Group, "create_dataset", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        db.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["db.h5"]


def test_truncated_file_raises(db, tmp_path):
    path = db.save(tmp_path / "db.h5")
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    with pytest.raises(ValueError, match="truncated or corrupt"):
        ReferenceDatabase.load(path)


def test_wrong_version_raises(db, tmp_path):
    path = db.save(tmp_path / "db.h5")
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = DATABASE_FORMAT_VERSION + 1
    with pytest.raises(ValueError, match="format version"):
        ReferenceDatabase.load(path)


def test_corrupted_frames_raise(db, tmp_path):
    path = db.save(tmp_path / "db.h5")
    with h5py.File(path, "r+") as f:
        data = f["packed"][...]
        data[0, 0] ^= np.uint32(1)
        f["packed"][...] = data
    with pytest.raises(ValueError, match="popcounts"):
        ReferenceDatabase.load(path)


def test_not_a_database_and_missing_file(tmp_path):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(ValueError, match="not a flash_jax reference database"):
        ReferenceDatabase.load(other)
    with pytest.raises(FileNotFoundError):
        ReferenceDatabase.load(tmp_path / "missing.h5")
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not hdf5 at all")
    with pytest.raises(ValueError, match="not a readable HDF5"):
        ReferenceDatabase.load(garbage)


def test_constructor_validates():
    config = FrameConfig()
    with pytest.raises(TypeError, match="uint32"):
        ReferenceDatabase(
            packed=np.zeros((2, 175), np.int32), popcounts=[0, 0], times_us=[0, 1], config=config
        )
    with pytest.raises(ValueError, match="words"):
        ReferenceDatabase(
            packed=np.zeros((2, 10), np.uint32), popcounts=[0, 0], times_us=[0, 1], config=config
        )
    with pytest.raises(ValueError, match="positions"):
        ReferenceDatabase(
            packed=np.zeros((2, 175), np.uint32),
            popcounts=[0, 0],
            times_us=[0, 1],
            config=config,
            positions=np.zeros((3, 1)),
            position_kind="metres",
        )


def test_saved_files_have_plain_open_permissions(db, tmp_path):
    # mkstemp makes 0600 temp files; the published file gets what open() would give
    path = db.save(tmp_path / "db.h5")
    mask = os.umask(0)
    os.umask(mask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~mask)


def test_index_is_built_once_per_layout_and_shared(db):
    import flash_jax as fj

    dense, trans = db.index(layout="dense"), db.index(layout="transposed")
    assert isinstance(dense, fj.DenseIndex) and isinstance(trans, fj.TransposedIndex)
    assert db.index(layout="dense") is dense and db.prepared() is dense
    both = db.index(layout="auto")
    assert both.dense is dense and both.transposed is trans  # "auto" reuses both
    assert dense.frame_size == db.config.frame_size == trans.frame_size
    queries = db.packed[:7]
    want = db.match(queries)
    for layout in ("dense", "transposed", "auto"):
        idx, score = db.index(layout=layout).search(queries)
        np.testing.assert_array_equal(np.asarray(idx), want[0])
        np.testing.assert_array_equal(np.asarray(score), want[1])
    # the Flash method searches a database through the same index
    method = fj.get_method("flash")
    prepared = method.prepare(db)
    assert prepared.index is dense
    idx, score = method.match(prepared, queries)
    np.testing.assert_array_equal(np.asarray(idx), want[0])
    with pytest.raises(ValueError, match="layout"):
        db.index(layout="bitsliced")
    assert db.subsample(2).index(layout="dense") is not dense
