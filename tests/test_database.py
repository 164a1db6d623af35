"""ReferenceDatabase: building, subsampling, querying, HDF5 round trip and bad files."""

import errno
import os
import sys
from fractions import Fraction
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import reference_match

from flash_jax import (
    FrameConfig,
    Positions,
    ReferenceDatabase,
    binary_frames,
    make_events,
    pack_frames,
)
from flash_jax.database import DATABASE_FORMAT_VERSION

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
import integrity_cost  # noqa: E402  (writes databases in the layout from before checksums)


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


def _match(db, queries, *, rac=True, layout="dense"):
    """The database's index searched, numpy results."""
    idx, score = db.index(layout=layout).search(queries, rac=rac)
    return np.asarray(idx), np.asarray(score)


def test_match_finds_itself_and_equals_flash_scores(db):
    # every non-empty reference frame, queried with itself, scores |R| (the maximum possible);
    # the kernel returns the lowest index among equal scorers
    from flash_jax import flash_scores

    queries = db.packed[:50]
    idx, score = _match(db, queries)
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
        idx, score = _match(db, queries, rac=rac, layout=layout)
        full = flash_scores(queries, db.packed, rac=rac)
        best = full.max(axis=1)
        np.testing.assert_array_equal(idx, np.argmax(full == best[:, None], axis=1))
        want_idx, want_score = _match(db, queries, rac=rac)
        np.testing.assert_array_equal(idx, want_idx)
        np.testing.assert_array_equal(score, want_score)
    assert db.index(layout="transposed") is db.index(layout="transposed")  # built once
    with pytest.raises(ValueError, match="layout"):
        _match(db, queries, layout="bitsliced")


def test_match_events_uses_the_database_config(db):
    events = _random_events(seed=1)
    idx, score, starts = db.match_events(events)
    packed, starts2 = db.query_frames(events)
    idx2, _ = _match(db, packed)
    np.testing.assert_array_equal(idx, idx2)
    np.testing.assert_array_equal(starts, starts2)


def test_query_with_other_frame_size_names_both_sizes(db):
    other = np.zeros((3, 32), np.uint32)
    with pytest.raises(ValueError, match="86x65"):
        _match(db, other)
    with pytest.raises(ValueError, match=r"43x32.*86x65"):
        db.check_compatible(FrameConfig(frame_size=(43, 32)))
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


# --------------------------------------------------------------------------- robustness


def _small_db(n=6, metadata=None):
    frames = np.zeros((n, 4, 8), dtype=bool)
    for i in range(n):
        frames[i, i % 4, : i + 1] = True
    packed = pack_frames(frames)
    return ReferenceDatabase(
        packed=packed,
        popcounts=frames.reshape(n, -1).sum(1),
        times_us=np.arange(n) * 10.0,
        config=FrameConfig(sensor_size=(8, 4), frame_size=(8, 4), window_us=10),
        metadata=dict(metadata or {}),
    )


def test_constructor_checks_popcounts_padding_and_times():
    good = _small_db()
    kw = dict(packed=good.packed, times_us=good.times_us, config=good.config)
    with pytest.raises(TypeError, match="popcounts must be integers"):
        ReferenceDatabase(popcounts=np.zeros(len(good)), **kw)  # float zeros: refused
    wrong = good.popcounts.copy()
    wrong[3] += 1
    with pytest.raises(ValueError, match=r"popcounts\[3\] = 5 but reference 3 has 4"):
        ReferenceDatabase(popcounts=wrong, **kw)
    with pytest.raises(ValueError, match=r"times_us\[2\] = nan"):
        ReferenceDatabase(
            packed=good.packed,
            popcounts=good.popcounts,
            times_us=[0, 1, np.nan, 3, 4, 5],
            config=good.config,
        )
    # 10x5 frames: 50 pixels in 2 words, 14 padding bits that must be zero
    cfg = FrameConfig(sensor_size=(10, 5), frame_size=(10, 5), window_us=1)
    packed = np.zeros((2, 2), np.uint32)
    packed[1, 1] = np.uint32(1 << 20)  # bit 52: past the 50 pixels
    with pytest.raises(ValueError, match="reference 1 has padding bits set"):
        ReferenceDatabase(packed=packed, popcounts=[0, 1], times_us=[0, 1], config=cfg)


def test_a_built_database_reads_back(tmp_path):
    # whatever the constructor accepts, save() writes and load() reads back
    db = _small_db(metadata={"a": 1})
    loaded = ReferenceDatabase.load(db.save(tmp_path / "db.h5"))
    np.testing.assert_array_equal(loaded.packed, db.packed)
    np.testing.assert_array_equal(loaded.popcounts, db.popcounts)


@pytest.mark.parametrize(
    "value",
    [[1, 2, 3], None, {"a": 1}, np.arange(3), b"bytes", 2**70, "a\0b", "\ud800", (1,), 1j],
    ids=repr,
)
def test_metadata_that_cannot_round_trip_is_refused_at_save_naming_the_key(tmp_path, value):
    db = _small_db()
    path = db.save(tmp_path / "db.h5")
    before = path.read_bytes()
    db.metadata["tags"] = value
    with pytest.raises((TypeError, ValueError), match="'tags'"):
        db.save(path)
    assert path.read_bytes() == before  # nothing written
    assert [p.name for p in tmp_path.iterdir()] == ["db.h5"]
    with pytest.raises((TypeError, ValueError), match="'tags'"):
        _small_db(metadata={"tags": value})  # refused at construction too


@settings(max_examples=40, deadline=None)
@given(
    meta=st.dictionaries(
        st.text(min_size=1, max_size=12).filter(lambda k: "\0" not in k),
        st.one_of(
            st.booleans(),
            st.integers(-(2**63), 2**63 - 1),
            st.floats(allow_nan=False),
            st.text(max_size=30).filter(lambda v: "\0" not in v),
        ),
        max_size=6,
    )
)
def test_allowed_metadata_round_trips_exactly(tmp_path_factory, meta):
    import math

    meta = {k: v for k, v in meta.items() if not any(0xD800 <= ord(c) < 0xE000 for c in k + str(v))}
    path = tmp_path_factory.mktemp("meta") / "db.h5"
    loaded = ReferenceDatabase.load(_small_db(metadata=meta).save(path))
    assert loaded.metadata.keys() == meta.keys()
    for k, v in meta.items():
        got = loaded.metadata[k]
        assert type(got) is type(v), (k, v, got)
        assert got == v or (isinstance(v, float) and math.isnan(v) and math.isnan(got))


def _chunk_offset(path, name):
    with h5py.File(path, "r") as f:
        return f[name].id.get_chunk_info(0).byte_offset


def test_a_byte_flipped_in_packed_without_changing_popcount_is_detected(tmp_path):
    path = _small_db().save(tmp_path / "db.h5")
    data = bytearray(path.read_bytes())
    off = _chunk_offset(path, "packed")
    # reference 1 is pixels 8 and 9 of row 1: byte 4 of its frame row = 0b11 in row 1...
    i = next(j for j in range(off, off + 24) if data[j] not in (0, 0xFF))
    b = data[i]
    one = next(k for k in range(8) if b >> k & 1)
    zero = next(k for k in range(8) if not b >> k & 1)
    data[i] = b ^ (1 << one) ^ (1 << zero)  # same number of set bits
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"db.h5.*'packed'.*checksum"):
        ReferenceDatabase.load(path)


@pytest.mark.parametrize("name", ["times_us", "popcounts"])
def test_a_byte_flipped_in_another_dataset_is_detected(tmp_path, name):
    path = _small_db().save(tmp_path / "db.h5")
    data = bytearray(path.read_bytes())
    data[_chunk_offset(path, name) + 9] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=rf"db.h5.*'{name}'.*checksum"):
        ReferenceDatabase.load(path)


def test_a_byte_flipped_in_the_attributes_is_detected(tmp_path):
    db = _small_db(metadata={"source": "a recording of 2026"})
    path = db.save(tmp_path / "db.h5")
    data = bytearray(path.read_bytes())
    i = data.find(b"a recording of 2026")
    assert i > 0
    data[i + 2] ^= 0x01  # "a recording" -> "a sec..." : still valid text, so a checksum is needed
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="db.h5.*corrupt"):
        ReferenceDatabase.load(path)


def _write_v1_without_checksums(path, db):
    # the layout of format version 1 as written before checksums (no filters, no 'integrity')
    integrity_cost.save_without_checksums(db, path)


def test_files_without_checksums_still_load(tmp_path):
    db = _small_db()
    path = tmp_path / "old.h5"
    _write_v1_without_checksums(path, db)
    loaded = ReferenceDatabase.load(path)
    np.testing.assert_array_equal(loaded.packed, db.packed)
    np.testing.assert_array_equal(loaded.times_us, db.times_us)


@pytest.mark.parametrize(
    "field,value,needle",
    [
        ("format_version", "abc", "'format_version' = 'abc' is not an integer"),
        ("sensor_width", "abc", "'sensor_width' = 'abc' is not an integer"),
        ("sensor_width", np.array([8, 8]), "'sensor_width' = .* is not an integer"),
        ("frame_height", 0, "'frame_height' = 0 must be >= 1"),
        ("window_us_denominator", 0, "'window_us_denominator' = 0 must be >= 1"),
        ("n_frames", -1, "'n_frames' = -1 must be >= 0"),
        ("n_frames", 7, r"dataset 'packed' is \(6, 1\), expected \(7, 1\)"),
        ("frame_width", 9, "bad frame configuration.*larger than the sensor"),
        ("window_us_numerator", True, "'window_us_numerator' = .* is not an integer"),
        ("format", np.array([b"a", b"b"]), "not a flash_jax reference database"),
        ("meta_tags", np.arange(3), "metadata attribute 'meta_tags' is ndarray"),
        ("integrity", "md5", "unknown integrity scheme 'md5'"),
    ],
)
def test_bad_attributes_are_value_errors_naming_file_and_field(tmp_path, field, value, needle):
    path = _small_db().save(tmp_path / "db.h5")
    with h5py.File(path, "r+") as f:
        f.attrs[field] = value
    with pytest.raises(ValueError, match=f"db.h5.*{needle}"):
        ReferenceDatabase.load(path)


def test_a_missing_attribute_is_named(tmp_path):
    path = _small_db().save(tmp_path / "db.h5")
    with h5py.File(path, "r+") as f:
        del f.attrs["frame_width"]
    with pytest.raises(ValueError, match="db.h5 lacks the attribute 'frame_width'"):
        ReferenceDatabase.load(path)


@pytest.mark.parametrize("name", ["packed", "popcounts", "times_us"])
def test_a_group_where_a_dataset_belongs_is_named(tmp_path, name):
    path = _small_db().save(tmp_path / "db.h5")
    with h5py.File(path, "r+") as f:
        del f[name]
        f.create_group(name)
    with pytest.raises(ValueError, match=f"db.h5: '{name}' is a Group, expected a dataset"):
        ReferenceDatabase.load(path)


@pytest.mark.parametrize(
    "name,data,needle",
    [
        ("packed", np.zeros((6, 1), np.float32), "dtype float32, expected uint32"),
        ("times_us", np.array(["a"] * 6, dtype="S1"), "dtype |S1, expected floating"),
        ("popcounts", np.zeros((6, 2), np.int32), r"is \(6, 2\), expected \(6,\)"),
    ],
)
def test_wrong_dataset_dtype_or_shape_is_named(tmp_path, name, data, needle):
    path = _small_db().save(tmp_path / "db.h5")
    with h5py.File(path, "r+") as f:
        del f[name]
        f[name] = data
    with pytest.raises(ValueError, match=f"db.h5.*'{name}'.*{needle}".replace("|", r"\|")):
        ReferenceDatabase.load(path)


def test_a_file_declaring_a_billion_frames_is_refused_before_reading(tmp_path, monkeypatch):
    path = tmp_path / "crafted.h5"
    _write_v1_without_checksums(path, _small_db())
    n = 10**9
    with h5py.File(path, "r+") as f:
        f.attrs["n_frames"] = n
        for name, shape, dtype in [
            ("packed", (n, 1), np.uint32),
            ("popcounts", (n,), np.int32),
            ("times_us", (n,), np.float64),
        ]:
            del f[name]
            f.create_dataset(name, shape=shape, dtype=dtype, chunks=(1024, *shape[1:]))
    assert path.stat().st_size < 100_000  # tiny file, 16 GB declared
    monkeypatch.setenv("FLASH_JAX_MAX_BYTES", "8GB")
    with pytest.raises(ValueError, match=r"crafted.h5: 1,000,000,000 frames x 16 B = 16 GB"):
        ReferenceDatabase.load(path)


def test_save_to_an_empty_path_or_a_folder_is_a_value_error(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    db = _small_db()
    with pytest.raises(ValueError, match="empty path"):
        db.save("")
    with pytest.raises(ValueError, match="names a folder"):
        db.save(tmp_path)
    with pytest.raises(ValueError, match="is a folder"):
        ReferenceDatabase.load(tmp_path)
    assert list(tmp_path.iterdir()) == []


@settings(max_examples=60, deadline=None)
@given(
    field=st.sampled_from(
        [
            "format",
            "format_version",
            "sensor_width",
            "sensor_height",
            "frame_width",
            "frame_height",
            "window_us_numerator",
            "window_us_denominator",
            "n_frames",
            "integrity",
            "meta_x",
        ]
    ),
    value=st.one_of(
        st.integers(-(2**63), 2**63 - 1),
        st.floats(),
        st.text(max_size=8).filter(lambda v: "\0" not in v),
        st.booleans(),
        st.lists(st.integers(-5, 5), min_size=1, max_size=3).map(np.array),
    ),
    digest=st.booleans(),
)
def test_any_damaged_attribute_loads_or_is_a_value_error(tmp_path_factory, field, value, digest):
    path = _small_db().save(tmp_path_factory.mktemp("fuzz") / "db.h5")
    try:
        with h5py.File(path, "r+") as f:
            if not digest:  # as an old file: the fields' own checks must catch the damage
                del f.attrs["integrity"]
            f.attrs[field] = value
    except (TypeError, ValueError, UnicodeEncodeError):
        return  # h5py cannot even write it
    try:
        loaded = ReferenceDatabase.load(path)
    except ValueError as err:
        assert "db.h5" in str(err)
        return
    assert len(loaded) == 6  # what loads is a valid database


def test_integrity_cost_script_runs(tmp_path, capsys):
    import json

    assert integrity_cost.main(["--n-refs", "50", "--runs", "1", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "integrity_cost.json").read_text())
    assert [r["step"].split(",")[0] for r in report["rows"]] == ["load", "load", "read packed"] + [
        "read packed"
    ]
    assert report["packed_bytes"] == 50 * 175 * 4
    assert (tmp_path / "integrity_cost.md").read_text().startswith("# Load-time cost")


@settings(max_examples=40, deadline=None)
@given(
    delta=st.lists(st.integers(-3, 3), min_size=6, max_size=6),
    pad_bit=st.one_of(st.none(), st.integers(0, 13)),
)
def test_construction_accepts_exactly_what_load_reads_back(tmp_path_factory, delta, pad_bit):
    # 10x5 frames: 50 pixels, 2 words, 14 padding bits; popcounts off by delta, maybe a pad bit
    rng = np.random.default_rng(abs(sum(delta)) + 7)
    frames = rng.random((6, 5, 10)) < 0.3
    packed = pack_frames(frames)
    if pad_bit is not None:
        packed[2, 1] |= np.uint32(1 << (18 + pad_bit))
    true_counts = frames.reshape(6, -1).sum(1) + (pad_bit is not None) * (np.arange(6) == 2)
    cfg = FrameConfig(sensor_size=(10, 5), frame_size=(10, 5), window_us=1)
    kw = dict(packed=packed, popcounts=true_counts + np.array(delta), times_us=np.arange(6.0))
    if pad_bit is not None or any(delta):
        with pytest.raises(ValueError, match="padding bits|popcounts"):
            ReferenceDatabase(config=cfg, **kw)
        return
    db = ReferenceDatabase(config=cfg, **kw)
    loaded = ReferenceDatabase.load(db.save(tmp_path_factory.mktemp("c") / "db.h5"))
    np.testing.assert_array_equal(loaded.packed, packed)
    np.testing.assert_array_equal(loaded.popcounts, true_counts)


def test_index_is_built_once_per_layout_and_shared(db):
    import flash_jax as fj

    dense, trans = db.index(layout="dense"), db.index(layout="transposed")
    assert isinstance(dense, fj.DenseIndex) and isinstance(trans, fj.TransposedIndex)
    assert db.index(layout="dense") is dense
    both = db.index(layout="auto")
    assert both.dense is dense and both.transposed is trans  # "auto" reuses both
    assert dense.frame_size == db.config.frame_size == trans.frame_size
    queries = db.packed[:7]
    want = _match(db, queries)
    for layout in ("dense", "transposed", "auto"):
        idx, score = db.index(layout=layout).search(queries)
        np.testing.assert_array_equal(np.asarray(idx), want[0])
        np.testing.assert_array_equal(np.asarray(score), want[1])
    # the Flash method searches a database through the same index
    method = fj.get_method("flash")
    prepared = method.prepare(db)
    assert prepared is dense
    idx, score = method.match(prepared, queries)
    np.testing.assert_array_equal(np.asarray(idx), want[0])
    with pytest.raises(ValueError, match="layout"):
        db.index(layout="bitsliced")
    assert db.subsample(2).index(layout="dense") is not dense


@pytest.mark.parametrize("layout", ["dense", "transposed", "auto"])
def test_a_replaced_database_never_serves_a_stale_index(db, layout):
    # the indexes are kept per database object: a database made by replace() (other
    # frames, same config) builds its own, and the original keeps its own
    import dataclasses

    old = db.index(layout=layout)
    frames = db.packed[::-1].copy()  # the same frames in reverse order
    other = dataclasses.replace(db, packed=frames, popcounts=db.popcounts[::-1].copy())
    new = other.index(layout=layout)
    assert new is not old and db.index(layout=layout) is old
    assert new.n_refs == old.n_refs and other.index(layout=layout) is new
    queries = db.packed[:5]
    idx, _ = new.search(queries)
    want = reference_match(queries, frames, rac=True, k=1)[0][:, 0]  # independent reference
    np.testing.assert_array_equal(np.asarray(idx), want)
    old_idx, _ = old.search(queries)
    np.testing.assert_array_equal(
        np.asarray(old_idx), reference_match(queries, db.packed, rac=True, k=1)[0][:, 0]
    )


# --------------------------------------------------------------------------- partial loads


def _multi_chunk_db(tmp_path):
    """250 full-resolution references (2812 words): 93 rows per HDF5 chunk, 3 chunks."""
    cfg = FrameConfig(sensor_size=(346, 260), frame_size=(346, 260), window_us=125)
    rng = np.random.default_rng(5)
    bits = np.zeros((250, cfg.n_words * 32), bool)
    bits[:, : cfg.n_pixels] = rng.random((250, cfg.n_pixels)) < 0.01
    packed = np.packbits(bits, axis=1, bitorder="little").view("<u4").astype(np.uint32)
    db = ReferenceDatabase(
        packed=packed,
        popcounts=np.bitwise_count(packed).sum(axis=1),
        times_us=np.arange(250) * 125.0 + 0.5,
        config=cfg,
        positions=rng.normal(size=(250, 3)),
        position_kind="metres",
        metadata={"source": "partial"},
    )
    path = db.save(tmp_path / "db.h5")
    with h5py.File(path, "r") as f:
        assert f["packed"].chunks[0] == 93  # the chunking the tests below rely on
    return db, path


@pytest.mark.parametrize(
    "refs, rows",
    [(slice(0, 250), (0, 250)), (slice(40, 200), (40, 200)), (slice(None, 7), (0, 7)),
     (slice(249, None), (249, 250)), (slice(93, 93), (93, 93)), (slice(10, 11, 1), (10, 11))],
    ids=["whole", "across-chunks", "open-start", "open-stop", "empty", "step-1"],
)  # fmt: skip
def test_partial_load_reads_exactly_those_rows(tmp_path, refs, rows):
    from flash_jax.database_file import database_size

    db, path = _multi_chunk_db(tmp_path)
    a, b = rows
    part = ReferenceDatabase.load(path, refs=refs)
    assert database_size(path) == 250
    assert len(part) == b - a and part.ref_offset == a
    np.testing.assert_array_equal(part.packed, db.packed[a:b])
    np.testing.assert_array_equal(part.popcounts, db.popcounts[a:b])
    np.testing.assert_array_equal(part.times_us, db.times_us[a:b])
    np.testing.assert_array_equal(part.positions, db.positions[a:b])
    assert part.config == db.config and part.metadata == db.metadata
    assert part.position_kind == "metres"
    assert ReferenceDatabase.load(path).ref_offset == 0


def test_partial_load_verifies_the_chunks_it_reads(tmp_path):
    _, path = _multi_chunk_db(tmp_path)
    with h5py.File(path, "r") as f:
        third = f["packed"].id.get_chunk_info(2).byte_offset  # rows 186..249
    data = bytearray(path.read_bytes())
    data[third + 100] ^= 0x01
    path.write_bytes(bytes(data))
    # rows in the two intact chunks load (their checksums hold)...
    assert len(ReferenceDatabase.load(path, refs=slice(0, 186))) == 186
    # ...any row of the damaged chunk fails its checksum, as a whole load does
    with pytest.raises(ValueError, match=r"'packed'.*checksum"):
        ReferenceDatabase.load(path, refs=slice(180, 190))
    with pytest.raises(ValueError, match=r"'packed'.*checksum"):
        ReferenceDatabase.load(path)


def test_partial_load_checks_memory_for_its_rows_only(tmp_path, monkeypatch):
    _, path = _multi_chunk_db(tmp_path)
    # 250 rows need ~2.8 MB; a limit of 1 MB admits 50 rows, refuses the whole file
    monkeypatch.setenv("FLASH_JAX_MAX_BYTES", "1MB")
    assert len(ReferenceDatabase.load(path, refs=slice(100, 150))) == 50
    from flash_jax.limits import MemoryLimitError

    with pytest.raises(MemoryLimitError, match="250 frames"):
        ReferenceDatabase.load(path)
    with pytest.raises(MemoryLimitError, match="200 frames"):
        ReferenceDatabase.load(path, refs=slice(0, 200))


@pytest.mark.parametrize(
    "refs, error, match",
    [
        (slice(-5, None), ValueError, r"slice\(-5, 250\) is not a range of rows"),
        (slice(10, 251), ValueError, "holds 250 references"),
        (slice(20, 10), ValueError, "0 <= start <= stop"),
        (slice(0, 10, 2), ValueError, "step 1"),
        (slice(0.5, 10), TypeError, "refs.start must be an int"),
        ((0, 10), TypeError, "refs must be None or a slice"),
    ],
)
def test_partial_load_refuses_bad_ranges(tmp_path, refs, error, match):
    _, path = _multi_chunk_db(tmp_path)
    with pytest.raises(error, match=match):
        ReferenceDatabase.load(path, refs=refs)


def test_database_size_refuses_what_is_not_a_database(tmp_path):
    from flash_jax.database_file import database_size

    with pytest.raises(FileNotFoundError):
        database_size(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(ValueError, match="not a readable HDF5 file"):
        database_size(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(ValueError, match="not a flash_jax reference database"):
        database_size(tmp_path / "other.h5")


def test_ref_offset_must_be_a_non_negative_int():
    fields = {"packed": np.zeros((1, 1), np.uint32), "popcounts": [0], "times_us": [0.0]}
    config = FrameConfig(frame_size=(4, 4))
    for bad in (-1, 1.0, True):
        with pytest.raises(ValueError, match="ref_offset must be an int >= 0"):
            ReferenceDatabase(config=config, ref_offset=bad, **fields)
    assert ReferenceDatabase(config=config, ref_offset=5, **fields).ref_offset == 5


# --------------------------------------------------------------------------- a full disk

FULL_DISK_CHILD = r"""
import errno, gc, json, os, resource, signal, sys
import numpy as np
from flash_jax import FrameConfig, ReferenceDatabase, make_events, pack_frames, save_events
from flash_jax import load_events

writer, limit, folder, elsewhere = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
rng = np.random.default_rng(0)
n = 3000
frames = rng.random((n, 65, 86)) < 0.2
config = FrameConfig(sensor_size=(86, 65), frame_size=(86, 65), window_us=10)
big = ReferenceDatabase(packed=pack_frames(frames), popcounts=frames.reshape(n, -1).sum(1),
                        times_us=np.arange(n) * 10.0, config=config)
small = ReferenceDatabase(packed=big.packed[:40], popcounts=big.popcounts[:40],
                          times_us=big.times_us[:40], config=config)
m = 400_000
events = make_events(np.arange(m), rng.integers(0, 86, m), rng.integers(0, 65, m),
                     rng.integers(0, 2, m), sensor_size=(86, 65))

def save(obj, path):
    if writer == "database":
        obj.save(path)
    else:
        save_events(path, events if obj is big else events[:1000], sensor_size=(86, 65))

dest = os.path.join(folder, "out.h5")
save(small, dest)  # the previous output
before = open(dest, "rb").read()
if limit != "none":
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit: EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(limit), resource.RLIM_INFINITY))
try:
    save(big, dest)
    failure = None
except OSError as err:
    failure = [err.errno, str(err)]
gc.collect()
intact = open(dest, "rb").read() == before
left = sorted(os.listdir(folder))
# the same process goes on (the limit still in place): saves elsewhere, loads, searches
other = os.path.join(elsewhere, "other.h5")
save(small, other)
if writer == "database":
    loaded = ReferenceDatabase.load(other)
    idx, score = loaded.index().search(big.packed[:12])
    result = np.asarray(idx).tolist()
    same = bool(np.array_equal(loaded.packed, small.packed))
else:
    result = load_events(other).events["t"][-3:].tolist()
    same = bool(np.array_equal(load_events(other).events, events[:1000]))
gc.collect()
print(json.dumps({"failure": failure, "intact": intact, "left": left, "result": result,
                  "same": same}), flush=True)
"""


def _mount_tmpfs(folder: Path, size: str) -> None:
    import subprocess

    folder.mkdir()
    try:
        proc = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"cannot mount a small tmpfs here ({err}); the file-size limit variant runs")
    if proc.returncode != 0:
        pytest.skip(
            f"cannot mount a small tmpfs here ({proc.stderr.strip() or proc.returncode}: "
            "needs root); the file-size limit variant runs"
        )


@pytest.mark.parametrize("writer", ["database", "events"])
@pytest.mark.parametrize("disk", ["file-size-limit", "tmpfs-1MiB"])
def test_a_failed_save_on_a_full_disk_leaves_the_process_working(tmp_path, writer, disk):
    # before atomic_hdf5, h5py flushed the failed file's datasets at the next collection and
    # the process segfaulted (exit 139) after a correct OSError
    import json
    import subprocess

    from reference import reference_top1

    folder, elsewhere = tmp_path / "full", tmp_path / "elsewhere"
    elsewhere.mkdir()
    if disk == "tmpfs-1MiB":
        _mount_tmpfs(folder, "1m")
        limit = "none"
    else:
        folder.mkdir()
        limit = str(300_000)  # bytes per file: the previous output fits, the new one does not
    try:
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        env["PYTHONPATH"] = os.pathsep.join(
            [str(Path(__file__).resolve().parent.parent), env.get("PYTHONPATH", "")]
        )
        proc = subprocess.run(
            [sys.executable, "-c", FULL_DISK_CHILD, writer, limit, str(folder), str(elsewhere)],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
    finally:
        if disk == "tmpfs-1MiB":
            subprocess.run(["umount", str(folder)], check=False, timeout=30)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Exception ignored" not in proc.stderr and "Traceback" not in proc.stderr
    out = json.loads(proc.stdout.splitlines()[-1])
    code = {"file-size-limit": errno.EFBIG, "tmpfs-1MiB": errno.ENOSPC}[disk]
    assert out["failure"][0] == code and "out.h5" in out["failure"][1]
    assert out["intact"] and out["left"] == ["out.h5"]  # the previous file, no temporary
    assert out["same"]
    if writer == "database":  # an independent reference for the search of the reloaded file
        rng = np.random.default_rng(0)
        frames = rng.random((3000, 65, 86)) < 0.2
        packed = pack_frames(frames)
        want, _ = reference_top1(packed[:12], packed[:40], rac=True)
        assert out["result"] == want.tolist()
    else:
        assert out["result"] == [997, 998, 999]


# --------------------------------------------------------------------------- damaged files


def test_an_attribute_name_that_is_not_text_is_a_value_error(tmp_path):
    # a damaged name reads back as bytes: `startswith` raised TypeError before
    path = _small_db().save(tmp_path / "db.h5")
    with h5py.File(path, "r+") as f:
        f.attrs[b"meta_\xff\xfe"] = 1
    with pytest.raises(ValueError, match=r"db.h5: attribute name b'meta_\\xff\\xfe' is not text"):
        ReferenceDatabase.load(path)


def test_h5py_errors_inside_a_damaged_old_file_are_value_errors(tmp_path):
    # the layout before checksums: damage around the dataset names (the root group's link
    # storage) made h5py raise RuntimeError ('bad heap free list'), which escaped
    path = tmp_path / "old.h5"
    _write_v1_without_checksums(path, _small_db())
    data = path.read_bytes()
    outcomes = set()
    for name in (b"packed", b"popcounts", b"times_us"):
        i = data.find(name)
        for j in range(i, i + 64):
            bad = bytearray(data)
            bad[j] ^= 0xFF
            path.write_bytes(bytes(bad))
            try:
                ReferenceDatabase.load(path)
                outcomes.add("loaded")
            except ValueError as err:
                assert "old.h5" in str(err)
                outcomes.add("ValueError")
    assert "ValueError" in outcomes


def test_strings_are_stored_inline_and_old_heap_strings_still_load(tmp_path):
    db = _small_db(metadata={"source": "a recording"})
    path = db.save(tmp_path / "db.h5")
    assert b"GCOL" not in path.read_bytes()  # no global heap: every string is checksummed
    with h5py.File(path, "r+") as f:  # as files saved before: variable-length strings
        for key in ("format", "integrity", "meta_source", "attributes_sha256"):
            value = f.attrs[key].decode()
            del f.attrs[key]
            f.attrs[key] = value
    assert b"GCOL" in path.read_bytes()
    loaded = ReferenceDatabase.load(path)  # the digest covers both forms alike
    assert loaded.metadata == {"source": "a recording"}
    np.testing.assert_array_equal(loaded.packed, db.packed)


def test_save_cost_script_runs(tmp_path):
    import json

    import save_cost  # experiments/ is on sys.path (above)

    assert save_cost.main(["--n-refs", "50", "--runs", "1", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "save_cost.json").read_text())
    assert [r["write"] for r in report["rows"]] == [
        "save (atomic_hdf5 sink)",
        "plain h5py write (sec2)",
    ]
    assert all(r["p50_s"] > 0 for r in report["rows"]) and report["meta"]["file_bytes"] > 50 * 700
