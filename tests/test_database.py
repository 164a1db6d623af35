"""ReferenceDatabase: building, subsampling, querying, HDF5 round trip and bad files."""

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
