"""Tests of flash_jax.readers: every format against independent references."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flash_jax.events import EVENT_DTYPE, make_events
from flash_jax.readers import EventFile, iter_events, load_events, save_events
from flash_jax.readers.hdf5 import FORMAT_NAME

SENSOR = (346, 260)


def random_events(n=500, seed=0, sensor=SENSOR, t0=1_600_000_000_000_000):
    rng = np.random.default_rng(seed)
    t = t0 + np.sort(rng.integers(0, 2_000_000, n))
    x = rng.integers(0, sensor[0], n)
    y = rng.integers(0, sensor[1], n)
    p = rng.integers(0, 2, n)
    return make_events(t, x, y, p, sensor_size=sensor)


# --------------------------------------------------------------------------
# flash_jax HDF5 event file


def test_save_load_roundtrip_and_layout(tmp_path):
    ev = random_events()
    path = save_events(tmp_path / "ev.h5", ev, sensor_size=SENSOR, attrs={"seed": 7})
    # The on-disk layout, read with h5py directly.
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == FORMAT_NAME
        assert int(f.attrs["format_version"]) == 1
        assert (int(f.attrs["sensor_width"]), int(f.attrs["sensor_height"])) == SENSOR
        np.testing.assert_array_equal(f["events/t"][:], ev["t"])
        np.testing.assert_array_equal(f["events/x"][:], ev["x"])
        assert f["events/t"].dtype == np.int64 and f["events/p"].dtype == np.int8
    out = load_events(path)
    assert isinstance(out, EventFile)
    assert out.events.dtype == EVENT_DTYPE
    np.testing.assert_array_equal(out.events, ev)
    assert out.sensor_size == SENSOR
    assert out.metadata["attrs"] == {"seed": 7}
    assert out.metadata["format"] == "flash-hdf5"


def test_save_is_atomic_and_leaves_no_temp(tmp_path, monkeypatch):
    ev = random_events(50)
    target = tmp_path / "ev.h5"
    save_events(target, ev, sensor_size=SENSOR)
    before = target.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        save_events(target, random_events(80, seed=1), sensor_size=SENSOR)
    assert target.read_bytes() == before  # old file intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev.h5"]  # temp removed


def test_save_empty_stream(tmp_path):
    empty = np.empty(0, dtype=EVENT_DTYPE)
    out = load_events(save_events(tmp_path / "e.h5", empty, sensor_size=(4, 3)))
    assert len(out.events) == 0 and out.sensor_size == (4, 3)


def test_save_validates(tmp_path):
    ev = random_events(10)
    with pytest.raises(ValueError, match="outside the sensor"):
        save_events(tmp_path / "a.h5", ev, sensor_size=(5, 5))
    with pytest.raises(ValueError, match="reserved"):
        save_events(tmp_path / "a.h5", ev, sensor_size=SENSOR, attrs={"format": "x"})
    assert not (tmp_path / "a.h5").exists()


def test_flash_hdf5_time_range_and_sensor_mismatch(tmp_path):
    ev = random_events(300)
    path = save_events(tmp_path / "ev.h5", ev, sensor_size=SENSOR)
    t0, t1 = int(ev["t"][40]), int(ev["t"][200])
    got = load_events(path, t_range_us=(t0, t1)).events
    np.testing.assert_array_equal(got, ev[(ev["t"] >= t0) & (ev["t"] < t1)])
    with pytest.raises(ValueError, match="declares a 346x260 sensor"):
        load_events(path, sensor_size=(640, 480))


def test_flash_hdf5_rejects_newer_version_and_missing_dataset(tmp_path):
    path = save_events(tmp_path / "ev.h5", random_events(20), sensor_size=SENSOR)
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(ValueError, match="format_version 99"):
        load_events(path)
    path2 = save_events(tmp_path / "ev2.h5", random_events(20), sensor_size=SENSOR)
    with h5py.File(path2, "a") as f:
        del f["events/p"]
    with pytest.raises(ValueError, match="missing dataset /events/p"):
        load_events(path2)


def test_flash_hdf5_truncated(tmp_path):
    path = save_events(tmp_path / "ev.h5", random_events(5000), sensor_size=SENSOR)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_events(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.h5"):
        load_events(tmp_path / "nope.h5")


# --------------------------------------------------------------------------
# dispatch


def test_dispatch_sniffs_content_when_the_extension_lies(tmp_path):
    ev = random_events(30)
    real = save_events(tmp_path / "ev.h5", ev, sensor_size=SENSOR)
    liar = tmp_path / "events.txt"
    liar.write_bytes(real.read_bytes())
    out = load_events(liar)
    assert out.metadata["format"] == "flash-hdf5"
    np.testing.assert_array_equal(out.events, ev)


def test_dispatch_rejects_wrong_and_unknown_formats(tmp_path):
    fake = tmp_path / "x.parquet"
    fake.write_text("0.1 1 2 1\n")
    with pytest.raises(ValueError, match="does not start with the parquet signature"):
        load_events(fake)
    odd = tmp_path / "x.weird"
    odd.write_bytes(b"\x00\x01\x02")
    with pytest.raises(ValueError, match="cannot tell the format"):
        load_events(odd)
    with pytest.raises(ValueError, match="unknown event format"):
        load_events(odd, format="mp4")
    h5 = save_events(tmp_path / "ev.h5", random_events(5), sensor_size=SENSOR)
    with pytest.raises(ValueError, match="not a parquet|not a readable parquet"):
        load_events(h5, format="parquet", sensor_size=SENSOR)


# --------------------------------------------------------------------------
# AEDAT4 (real DAVIS346 clip), checked against the aedat package itself


def test_aedat4_matches_the_aedat_package(aedat_clip):
    import aedat

    decoder = aedat.Decoder(str(aedat_clip))
    streams = decoder.id_to_stream()
    (sid,) = [k for k, v in streams.items() if v["type"] == "events"]
    raw = np.concatenate([p["events"] for p in decoder if "events" in p])
    out = load_events(aedat_clip)
    assert out.metadata["format"] == "aedat4"
    assert out.sensor_size == (streams[sid]["width"], streams[sid]["height"]) == (346, 260)
    assert len(out.events) == len(raw) == 78_830
    assert out.events["t"][0] == raw["t"].min() and out.events["t"][-1] == raw["t"].max()
    span_s = (out.events["t"][-1] - out.events["t"][0]) / 1e6
    assert 2.3 < span_s < 2.4
    np.testing.assert_array_equal(out.events["x"], raw["x"])
    np.testing.assert_array_equal(out.events["p"], raw["on"].astype(np.int8))


def test_aedat4_errors(aedat_clip, tmp_path):
    with pytest.raises(ValueError, match="declares a 346x260 sensor"):
        load_events(aedat_clip, sensor_size=(240, 180))
    data = aedat_clip.read_bytes()
    cut = tmp_path / "cut.aedat4"
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_events(cut)
    wrong = tmp_path / "wrong.aedat4"
    wrong.write_bytes(b"#!AER-DAT2.0\r\n" + b"\x00" * 64)
    with pytest.raises(ValueError, match=r"AEDAT 2\.0 \(jAER.*does not read"):
        load_events(wrong)
    with pytest.raises(ValueError, match="is not an AEDAT4 file"):
        load_events(wrong, format="aedat4")


def test_aedat4_time_range(aedat_clip):
    full = load_events(aedat_clip).events
    t0 = int(full["t"][0]) + 500_000
    t1 = t0 + 250_000
    part = load_events(aedat_clip, t_range_us=(t0, t1)).events
    np.testing.assert_array_equal(part, full[(full["t"] >= t0) & (full["t"] < t1)])


# --------------------------------------------------------------------------
# parquet


def write_parquet(path, ev, *, row_group_size=100, **columns):
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = {"t": ev["t"], "x": ev["x"], "y": ev["y"], "p": ev["p"]}
    data.update(columns)
    pq.write_table(pa.table(data), path, row_group_size=row_group_size)
    return path


def test_parquet_roundtrip_and_row_group_pushdown(tmp_path):
    ev = random_events(1000)
    path = write_parquet(tmp_path / "ev.parquet", ev, row_group_size=100)
    full = load_events(path, sensor_size=SENSOR)
    np.testing.assert_array_equal(full.events, ev)
    assert full.metadata["row_groups"] == 10 and full.metadata["row_groups_read"] == 10
    t0, t1 = int(ev["t"][250]), int(ev["t"][420])
    part = load_events(path, sensor_size=SENSOR, t_range_us=(t0, t1))
    np.testing.assert_array_equal(part.events, ev[(ev["t"] >= t0) & (ev["t"] < t1)])
    # rows 250..419 live in row groups 2, 3, 4 (plus a neighbour on a tie)
    assert 3 <= part.metadata["row_groups_read"] <= 4


def test_parquet_bool_polarity_and_extra_columns(tmp_path):
    ev = random_events(50)
    path = write_parquet(tmp_path / "ev.parquet", ev, p=ev["p"].astype(bool), extra=np.arange(50))
    np.testing.assert_array_equal(load_events(path, sensor_size=SENSOR).events, ev)


def test_parquet_errors(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    ev = random_events(300)
    path = write_parquet(tmp_path / "ev.parquet", ev)
    with pytest.raises(ValueError, match="do not record the sensor size"):
        load_events(path)
    with pytest.raises(ValueError, match="outside the sensor"):
        load_events(path, sensor_size=(100, 100))
    nop = tmp_path / "nop.parquet"
    pq.write_table(pa.table({"t": ev["t"], "x": ev["x"], "y": ev["y"]}), nop)
    with pytest.raises(ValueError, match=r"missing column\(s\) \[\"p->'p'\"\]"):
        load_events(nop, sensor_size=SENSOR)
    shuffled = ev.copy()
    shuffled[[10, 250]] = shuffled[[250, 10]]
    unsorted = write_parquet(tmp_path / "unsorted.parquet", shuffled)
    with pytest.raises(ValueError, match="not sorted"):
        load_events(unsorted, sensor_size=SENSOR)
    fixed = load_events(unsorted, sensor_size=SENSOR, sort=True).events
    np.testing.assert_array_equal(fixed["t"], np.sort(shuffled["t"]))
    data = path.read_bytes()
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(data[: len(data) - 40])
    with pytest.raises(ValueError, match="parquet"):
        load_events(cut, sensor_size=SENSOR)
    floats = write_parquet(tmp_path / "f.parquet", ev, t=ev["t"] + 0.5)
    with pytest.raises(ValueError, match="whole numbers"):
        load_events(floats, sensor_size=SENSOR)


# --------------------------------------------------------------------------
# ROS1 bag, written with rosbags' own Writer and serializer


def write_bag(path, messages, *, topic="/dvs/events", width=346, height=260):
    from rosbags.rosbag1 import Writer

    from flash_jax.readers.rosbag import dvs_typestore

    store = dvs_typestore()
    Event = store.types["dvs_msgs/msg/Event"]
    EventArray = store.types["dvs_msgs/msg/EventArray"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    with Writer(path) as writer:
        conn = writer.add_connection(topic, "dvs_msgs/msg/EventArray", typestore=store)
        for seq, evs in enumerate(messages):
            stamp = Time(sec=int(evs["t"][0] // 10**6), nanosec=0) if len(evs) else Time(0, 0)
            items = [
                Event(
                    x=int(e["x"]),
                    y=int(e["y"]),
                    ts=Time(sec=int(e["t"] // 10**6), nanosec=int(e["t"] % 10**6) * 1000),
                    polarity=bool(e["p"]),
                )
                for e in evs
            ]
            msg = EventArray(
                header=Header(seq=seq, stamp=stamp, frame_id="cam"),
                height=height,
                width=width,
                events=items,
            )
            raw = store.serialize_ros1(msg, "dvs_msgs/msg/EventArray")
            writer.write(conn, 10**9 * (seq + 1), raw)
    return path


def test_rosbag_matches_rosbags_deserializer(tmp_path):
    from rosbags.rosbag1 import Reader

    from flash_jax.readers.rosbag import dvs_typestore

    ev = random_events(120)
    path = write_bag(tmp_path / "ev.bag", [ev[:50], ev[50:51], ev[51:0], ev[51:]])
    out = load_events(path)
    assert out.sensor_size == SENSOR and out.metadata["messages"] == 4
    # independent decode: rosbags' generic deserializer
    store = dvs_typestore()
    ref = []
    with Reader(path) as reader:
        for conn, _, raw in reader.messages():
            msg = store.deserialize_ros1(raw, conn.msgtype)
            ref += [
                (e.ts.sec * 10**6 + e.ts.nanosec // 1000, e.x, e.y, int(e.polarity))
                for e in msg.events
            ]
    ref = np.array(ref)
    np.testing.assert_array_equal(out.events["t"], ref[:, 0])
    np.testing.assert_array_equal(out.events["x"], ref[:, 1])
    np.testing.assert_array_equal(out.events["y"], ref[:, 2])
    np.testing.assert_array_equal(out.events["p"], ref[:, 3])
    np.testing.assert_array_equal(out.events, ev)


def test_rosbag_errors(tmp_path):
    ev = random_events(40)
    path = write_bag(tmp_path / "ev.bag", [ev[:20], ev[20:]])
    with pytest.raises(ValueError, match="no topic '/davis/events'"):
        load_events(path, topic="/davis/events")
    with pytest.raises(ValueError, match="declares a 346x260"):
        load_events(path, sensor_size=(240, 180))
    backwards = write_bag(tmp_path / "back.bag", [ev[20:], ev[:20]])
    with pytest.raises(ValueError, match="not sorted"):
        load_events(backwards)
    np.testing.assert_array_equal(load_events(backwards, sort=True).events, ev)
    small = write_bag(tmp_path / "small.bag", [ev], width=100, height=100)
    with pytest.raises(ValueError, match="outside the sensor 100x100"):
        load_events(small)
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_events(cut)


# --------------------------------------------------------------------------
# DSEC-style HDF5


def write_dsec(path, t_rel, ev, t_offset):
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        g["t"] = t_rel.astype(np.uint32)
        g["x"], g["y"], g["p"] = ev["x"], ev["y"], ev["p"].astype(np.uint8)
        f["t_offset"] = np.int64(t_offset)
        # reference ms_to_idx from its definition: first index with t >= k ms
        n_ms = int(t_rel[-1] // 1000) + 1
        f["ms_to_idx"] = np.array(
            [next(i for i, v in enumerate(t_rel) if v >= k * 1000) for k in range(n_ms)],
            dtype=np.uint64,
        )
    return path


def test_dsec_offsets_and_ms_to_idx_pushdown(tmp_path):
    ev = random_events(400, sensor=(640, 480), t0=0)
    ev["t"] = np.sort(np.random.default_rng(1).integers(0, 50_000, 400))
    offset = 1_600_000_000_000_000
    path = write_dsec(tmp_path / "events.h5", ev["t"], ev, offset)
    out = load_events(path, sensor_size=(640, 480))
    assert out.metadata["format"] == "dsec-hdf5" and out.metadata["t_offset_us"] == offset
    np.testing.assert_array_equal(out.events["t"], ev["t"] + offset)
    np.testing.assert_array_equal(out.events["x"], ev["x"])
    rel = load_events(path, sensor_size=(640, 480), apply_t_offset=False).events
    np.testing.assert_array_equal(rel["t"], ev["t"])
    t0, t1 = offset + 12_345, offset + 30_001
    part = load_events(path, sensor_size=(640, 480), t_range_us=(t0, t1))
    keep = (ev["t"] + offset >= t0) & (ev["t"] + offset < t1)
    np.testing.assert_array_equal(part.events["t"], ev["t"][keep] + offset)
    lo, hi = part.metadata["read_slice"]
    assert hi - lo < len(ev)  # only a slice was read
    with pytest.raises(ValueError, match="do not record the sensor size"):
        load_events(path)


@pytest.mark.parametrize("n", [0, 1, 2**14 + 3])
def test_dsec_offset_added_while_packing_equals_h5py_plus_offset(tmp_path, n):
    """The offset added block by block inside make_events equals h5py's columns + offset,
    for an empty file, one event, a stream across a packing block and huge offsets;
    the errors are the same as before (overflow named, coordinates named)."""
    rng = np.random.default_rng(n)
    t_rel = np.sort(rng.integers(0, 2**32, n)).astype(np.uint32)
    x = rng.integers(0, 640, n).astype(np.uint16)
    y = rng.integers(0, 480, n).astype(np.uint16)
    p = rng.integers(0, 2, n).astype(np.uint8)
    if n:
        t_rel[-1], x[-1] = 2**32 - 1, 639  # the largest relative time, the last column
    offset = 2**63 - 2**32  # the largest offset for which every uint32 t fits int64
    path = tmp_path / "d.h5"
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        g["t"], g["x"], g["y"], g["p"] = t_rel, x, y, p
        f["t_offset"] = np.int64(offset)
    with h5py.File(path, "r") as f:  # the independent decoder alone
        want_t = [int(v) + offset for v in f["events/t"][()]]
        want_x, want_y, want_p = (f[f"events/{c}"][()].tolist() for c in "xyp")
    out = load_events(path, sensor_size=(640, 480)).events
    assert out.dtype == EVENT_DTYPE and len(out) == n
    assert out["t"].tolist() == want_t
    assert out["x"].tolist() == want_x and out["y"].tolist() == want_y
    assert out["p"].tolist() == want_p
    if n == 0:
        return
    first = int(np.flatnonzero(x >= 300)[0])
    with pytest.raises(
        ValueError, match=rf"d\.h5: x\[{first}\] = {x[first]} is outside the sensor"
    ):
        load_events(path, sensor_size=(300, 480))
    with h5py.File(path, "a") as f:
        del f["t_offset"]
        f["t_offset"] = np.int64(2**63 - 1)
    with pytest.raises(ValueError, match=r"d\.h5: /events/t \+ /t_offset overflows int64"):
        load_events(path, sensor_size=(640, 480))


def test_dsec_corrupt_index_and_missing_field(tmp_path):
    ev = random_events(100, sensor=(640, 480), t0=0)
    ev["t"] = np.arange(100) * 100
    path = write_dsec(tmp_path / "a.h5", ev["t"], ev, 0)
    with h5py.File(path, "a") as f:
        f["ms_to_idx"][3] = 5
    with pytest.raises(ValueError, match=r"ms_to_idx\[3\] = 5 is inconsistent"):
        load_events(path, sensor_size=(640, 480), t_range_us=(3000, 6000))
    with h5py.File(path, "a") as f:
        del f["events/y"]
    with pytest.raises(ValueError, match="missing dataset /events/y"):
        load_events(path, sensor_size=(640, 480))


# --------------------------------------------------------------------------
# text


def test_text_seconds_to_microseconds_exactly(tmp_path):
    path = tmp_path / "events.txt"
    path.write_text(
        "# t x y p\n"
        "1587452593.000001 1 2 1\n"
        "1587452593.000002 3 4 0\n"
        "\n"
        "1587452593.1 5 6 1\n"
        "1587452594 7 8 0\n"
        "1587452594.0000015 0 0 1\n"
    )
    out = load_events(path, sensor_size=(10, 10))
    # float parsing would give ...593000000.95 etc.; the decimal reading is exact
    assert out.events["t"].tolist() == [
        1587452593000001,
        1587452593000002,
        1587452593100000,
        1587452594000000,
        1587452594000002,  # 1.5 µs rounds half up
    ]
    assert out.events["x"].tolist() == [1, 3, 5, 7, 0]
    assert out.events["p"].tolist() == [1, 0, 1, 0, 1]


def test_text_header_polarity_and_chunks(tmp_path):
    rng = np.random.default_rng(3)
    n = 257
    t_us = np.sort(rng.integers(0, 5 * 10**6, n))
    lines = ["240 180"] + [
        f"{ti // 10**6}.{ti % 10**6:06d} {xi} {yi} {pi}"
        for ti, xi, yi, pi in zip(
            t_us, rng.integers(0, 240, n), rng.integers(0, 180, n), rng.choice([-1, 1], n)
        )
    ]
    path = tmp_path / "e.txt"
    path.write_text("\n".join(lines) + "\n")
    out = load_events(path, chunk_lines=50)
    assert out.sensor_size == (240, 180)
    np.testing.assert_array_equal(out.events["t"], t_us)
    expected_p = [1 if line.split()[3] == "1" else 0 for line in lines[1:]]
    assert out.events["p"].tolist() == expected_p


@pytest.mark.parametrize(
    "body, match",
    [
        ("0.1 1 2\n", "expected 4 columns"),
        ("1e-3 1 2 1\n", "not a plain non-negative decimal"),
        ("-0.5 1 2 1\n", "not a plain non-negative decimal"),
        ("0.1 1.5 2 1\n", "not an integer"),
        ("0.2 1 2 1\n0.1 1 2 1\n", "not sorted"),
        ("0.1 20 2 1\n", "outside the sensor"),
        ("0.1 1 2 3\n", "p must be"),
    ],
    ids=["three-columns", "scientific", "negative", "float-x", "unsorted", "outside", "polarity"],
)
def test_text_errors(tmp_path, body, match):
    path = tmp_path / "e.txt"
    path.write_text(body)
    with pytest.raises(ValueError, match=match):
        load_events(path, sensor_size=(10, 10))


def test_text_binary_garbage(tmp_path):
    path = tmp_path / "e.txt"
    path.write_bytes(b"0.1 1 2 1\n\xff\xfe\x00")
    with pytest.raises(ValueError, match="not a text event file"):
        load_events(path, sensor_size=(10, 10))


# --------------------------------------------------------------------------
# numpy


def test_npy_and_npz(tmp_path):
    ev = random_events(60)
    other = np.zeros(60, dtype=[("x", "i4"), ("y", "i4"), ("t", "f8"), ("p", "i2")])
    for name in ("x", "y", "t", "p"):
        other[name] = ev[name]
    np.save(tmp_path / "a.npy", other)
    np.testing.assert_array_equal(load_events(tmp_path / "a.npy", sensor_size=SENSOR).events, ev)
    np.savez(tmp_path / "b.npz", t=ev["t"], x=ev["x"], y=ev["y"], p=ev["p"], sensor_size=SENSOR)
    out = load_events(tmp_path / "b.npz")
    assert out.sensor_size == SENSOR
    np.testing.assert_array_equal(out.events, ev)
    np.savez(tmp_path / "c.npz", events=ev)
    np.testing.assert_array_equal(load_events(tmp_path / "c.npz", sensor_size=SENSOR).events, ev)


def test_numpy_errors(tmp_path):
    ev = random_events(60)
    np.save(tmp_path / "plain.npy", np.arange(10))
    with pytest.raises(TypeError, match="structured array"):
        load_events(tmp_path / "plain.npy", sensor_size=SENSOR)
    np.savez(tmp_path / "nop.npz", t=ev["t"], x=ev["x"], y=ev["y"])
    with pytest.raises(ValueError, match=r"missing \['p'\]"):
        load_events(tmp_path / "nop.npz", sensor_size=SENSOR)
    np.save(tmp_path / "full.npy", ev)
    data = (tmp_path / "full.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(data[: len(data) - 100])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_events(tmp_path / "cut.npy", sensor_size=SENSOR)
    rev = ev[::-1].copy()
    np.save(tmp_path / "rev.npy", rev)
    with pytest.raises(ValueError, match="not sorted"):
        load_events(tmp_path / "rev.npy", sensor_size=SENSOR)
    np.testing.assert_array_equal(
        load_events(tmp_path / "rev.npy", sensor_size=SENSOR, sort=True).events["t"], ev["t"]
    )


@settings(max_examples=200, deadline=None)
@given(
    whole=st.integers(0, 4_000_000_000),
    frac=st.text(alphabet="0123456789", min_size=0, max_size=9),
)
def test_parse_decimal_us_matches_fraction_reference(whole, frac):
    from fractions import Fraction

    from flash_jax.readers.text import parse_decimal_us

    text = f"{whole}.{frac}" if frac else str(whole)
    exact = Fraction(text) * 1_000_000
    expected = int(exact + Fraction(1, 2)) if exact >= 0 else None  # round half up
    assert parse_decimal_us([text])[0] == expected


def _events_for_corruption(n=20):
    return make_events(np.arange(n) * 10, np.arange(n) % 346, np.arange(n) % 260, np.arange(n) % 2)


def test_npy_and_npz_with_a_damaged_header_are_clear_errors(tmp_path):
    """numpy parses the header dict with its tokenizer: an unterminated dict raised
    tokenize.TokenError, which escaped the reader as a traceback."""
    ev = _events_for_corruption()
    good = tmp_path / "good.npy"
    np.save(good, ev)
    data = good.read_bytes()
    end = data.index(b"}")
    bad = tmp_path / "bad.npy"
    bad.write_bytes(data[:end] + b"(" + data[end + 1 :])  # '{... (' : EOF in the statement
    for call in (
        lambda: load_events(bad, sensor_size=(346, 260)),
        lambda: list(iter_events(bad, sensor_size=(346, 260))),
    ):
        with pytest.raises(ValueError, match=r"bad\.npy: not a readable \.npy"):
            call()
    import zipfile

    npz = tmp_path / "bad.npz"
    with zipfile.ZipFile(npz, "w") as zf:
        for name in "txyp":
            member = tmp_path / f"{name}.npy"
            np.save(member, ev[name])
            raw = member.read_bytes()
            end = raw.index(b"}")
            zf.writestr(f"{name}.npy", raw[:end] + b"(" + raw[end + 1 :])
    with pytest.raises(ValueError, match=r"bad\.npz: \.npz is truncated or corrupt"):
        load_events(npz, sensor_size=(346, 260))


def test_hdf5_listing_of_a_damaged_file_is_part_of_the_error(tmp_path, monkeypatch):
    """The 'missing dataset' message lists the file's objects; a damaged B-tree made
    h5py's visit raise RuntimeError ('Object visitation failed'), replacing the message."""
    path = tmp_path / "no_p.h5"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = 1
        f.attrs["sensor_width"], f.attrs["sensor_height"] = 346, 260
        for name in "txy":
            f[f"events/{name}"] = np.zeros(3, np.int64)

    def damaged(self, func):
        func("events")
        raise RuntimeError("Object visitation failed (addr overflow)")

    monkeypatch.setattr(h5py.Group, "visit", damaged)
    with pytest.raises(ValueError, match=r"missing dataset /events/p; found \['events', '\.\.\. "):
        load_events(path)


def test_a_damaged_npz_is_refused_and_its_file_closed(tmp_path):
    """np.load(path) leaks its file handle when a damaged zip fails inside NpzFile;
    the reader opens the file itself, so no descriptor stays open."""
    import gc

    fd_dir = Path("/proc/self/fd")
    if not fd_dir.is_dir():
        pytest.skip("counting open descriptors needs /proc/self/fd (Linux)")
    ev = _events_for_corruption(200)
    good = tmp_path / "good.npz"
    np.savez(good, **{k: ev[k] for k in "txyp"})
    data = good.read_bytes()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(data[:4] + bytes(len(data) // 2))  # zip magic, then nothing readable
    gc.collect()
    before = len(list(fd_dir.iterdir()))
    for _ in range(5):
        with pytest.raises(ValueError, match=r"bad\.npz: not a readable \.npy/\.npz file"):
            load_events(bad, sensor_size=(346, 260))
    gc.collect()
    assert len(list(fd_dir.iterdir())) == before


@pytest.mark.parametrize(
    "error",
    [
        KeyError("Unable to synchronously open object (invalid dataset size, likely corruption)"),
        RuntimeError("Unable to synchronously check link existence (bad heap free list)"),
    ],
)
def test_hdf5_errors_of_a_damaged_file_are_value_errors(tmp_path, monkeypatch, error):
    """What h5py raised inside damaged DSEC / flash files in the byte-flip fuzz
    (experiments/reader_fuzz.py) escaped as KeyError/RuntimeError tracebacks."""
    from flash_jax.readers import iter_events

    ev = random_events(100, sensor=(640, 480), t0=0)
    dsec = write_dsec(tmp_path / "d.h5", ev["t"], ev, 0)
    flash = tmp_path / "f.h5"
    save_events(flash, ev, sensor_size=(640, 480))

    def damaged(self, name, default=None):
        raise error

    monkeypatch.setattr(h5py.Group, "get", damaged)
    for path in (dsec, flash):
        for call in (
            lambda: load_events(path, sensor_size=(640, 480)),
            lambda: list(iter_events(path, sensor_size=(640, 480))),
        ):
            with pytest.raises(ValueError, match=r"\.h5: HDF5 file is damaged or truncated \("):
                call()


class PanicException(BaseException):
    """Stands in for pyo3's PanicException (a BaseException, named so)."""


def test_a_rust_panic_in_aedat_is_a_value_error(tmp_path, monkeypatch):
    aedat = pytest.importorskip("aedat", reason="aedat (flash-jax[aedat]) is not installed")
    path = tmp_path / "a.aedat4"
    path.write_bytes(b"#!AER-DAT4.0\r\n" + bytes(64))

    class Panics:
        def __init__(self, *args):
            raise PanicException("start byte index 620 is not a char boundary")

    monkeypatch.setattr(aedat, "Decoder", Panics)
    with pytest.raises(ValueError, match=r"cannot open AEDAT4 file, truncated or corrupt \(start"):
        load_events(path)

    class PanicsLater:
        def __init__(self, *args):
            pass

        def id_to_stream(self):
            return {0: {"type": "events", "width": 346, "height": 260}}

        def __iter__(self):
            return self

        def __next__(self):
            raise self.error

    PanicsLater.error = PanicException("index out of bounds")
    monkeypatch.setattr(aedat, "Decoder", PanicsLater)
    with pytest.raises(ValueError, match=r"AEDAT4 file is truncated or corrupt \(index out"):
        load_events(path)
    PanicsLater.error = KeyboardInterrupt()
    with pytest.raises(KeyboardInterrupt):
        load_events(path)


@pytest.mark.parametrize("name", ["events/x", "t_offset", "ms_to_idx"])
def test_hdf5_groups_where_datasets_belong_are_named(tmp_path, name):
    """A damaged DSEC file had a group at /events/x: 'Group' object has no attribute 'ndim'."""
    ev = random_events(100, sensor=(640, 480), t0=0)
    ev["t"] = np.arange(100) * 100
    path = write_dsec(tmp_path / "d.h5", ev["t"], ev, 0)
    with h5py.File(path, "a") as f:
        if name in f:
            del f[name]
        f.create_group(name)
    with pytest.raises(ValueError, match=rf"d\.h5: /{name} must be a dataset, is a Group"):
        load_events(path, sensor_size=(640, 480), t_range_us=(1000, 5000))
