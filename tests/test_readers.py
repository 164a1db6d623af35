"""Tests of flash_jax.readers: every format against independent references."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

from flash_jax.events import EVENT_DTYPE, make_events
from flash_jax.readers import EventFile, load_events, save_events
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
