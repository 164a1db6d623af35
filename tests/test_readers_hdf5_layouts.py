"""The HDF5 layouts users have beside flash_jax's and DSEC's: raw_events and Prophesee Metavision.

Every file is built here with h5py in the layout's documented structure
(Metavision: the SDK's record dtype, x/y uint16 at 0/2, p int16 at 4, t int64
at 8, 16 bytes; raw_events: evlib's int32 x/y, float64 seconds, bool p). The
events handed to h5py are the reference; times in seconds are checked
against exact rational arithmetic written out here.
"""

from __future__ import annotations

from fractions import Fraction

import h5py
import numpy as np
import pytest

from flash_jax.events import EVENT_DTYPE
from flash_jax.readers import iter_events, load_events, sniff_format
from flash_jax.readers._common import time_to_us

SIZE = (64, 48)
CD_DTYPE = np.dtype(
    {
        "names": ["x", "y", "p", "t"],
        "formats": ["<u2", "<u2", "<i2", "<i8"],
        "offsets": [0, 2, 4, 8],
        "itemsize": 16,
    }
)
ECF = 36559  # Prophesee's ECF codec, 0x8ECF


def reference(n=500, seed=0, t0=1_600_000_000_000_000):
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = t0 + np.sort(rng.integers(0, 20_000, n))
    ev["x"] = rng.integers(0, SIZE[0], n)
    ev["y"] = rng.integers(0, SIZE[1], n)
    ev["p"] = rng.integers(0, 2, n)
    return ev


def write_metavision(path, ev, *, geometry=b"64x48", filter=None, chunks=64):
    rec = np.zeros(len(ev), CD_DTYPE)
    for c in "txyp":
        rec[c] = ev[c]
    with h5py.File(path, "w") as f:
        f.attrs["version"] = b"1.0"
        f.attrs["format"] = b"ECF"
        f.attrs["generation"] = b"4.2"
        if geometry is not None:
            f.attrs["geometry"] = geometry
        if filter == ECF:
            # what the SDK writes, with chunks this HDF5 cannot decode (no ECF plugin here)
            ds = f.create_dataset(
                "CD/events",
                shape=(len(ev),),
                dtype=CD_DTYPE,
                chunks=(chunks,),
                compression=ECF,
                allow_unknown_filter=True,
            )
            for start in range(0, len(ev), chunks):
                ds.id.write_direct_chunk((start,), b"\x00ECF-compressed bytes")
        else:
            kw = {} if filter is None else {"compression": filter, "chunks": (chunks,)}
            f.create_dataset("CD/events", data=rec, **kw)
        f.create_dataset("CD/indexes", data=np.zeros(3, [("id", "<u8"), ("ts", "<i8")]))
        f.create_dataset("EXT_TRIGGER/events", data=np.zeros(0, [("p", "<i2"), ("t", "<i8")]))
    return path


def write_raw_events(path, t, ev, *, x_dtype=np.int32):
    with h5py.File(path, "w") as f:
        g = f.create_group("raw_events")
        kw = {"compression": "gzip", "compression_opts": 9, "maxshape": (None,)}  # as evlib does
        g.create_dataset("t", data=t, **kw)
        g.create_dataset("x", data=ev["x"].astype(x_dtype), **kw)
        g.create_dataset("y", data=ev["y"].astype(x_dtype), **kw)
        g.create_dataset("p", data=ev["p"].astype(bool), **kw)
    return path


# ------------------------------------------------------------------ Metavision


@pytest.mark.parametrize("filter", [None, "gzip", "lzf"])
@pytest.mark.parametrize("suffix", [".hdf5", ".h5", ".bin"])
def test_metavision_file_is_sniffed_and_read_exactly(tmp_path, filter, suffix):
    ev = reference()
    path = write_metavision(tmp_path / f"rec{suffix}", ev, filter=filter)
    assert sniff_format(path) == "hdf5"
    out = load_events(path)
    assert out.sensor_size == SIZE and out.metadata["format"] == "metavision-hdf5"
    assert out.metadata["attrs"]["generation"] == "4.2"
    np.testing.assert_array_equal(out.events, ev)
    parts = list(iter_events(path, chunk_events=77))
    np.testing.assert_array_equal(np.concatenate(parts), ev)
    t0, t1 = int(ev["t"][100]) + 0.5, int(ev["t"][400])
    part = load_events(path, t_range_us=(t0, t1)).events
    np.testing.assert_array_equal(part, ev[(ev["t"] > t0) & (ev["t"] < t1)])
    streamed = np.concatenate(list(iter_events(path, chunk_events=50, t_range_us=(t0, t1))))
    np.testing.assert_array_equal(streamed, part)


def test_metavision_ecf_without_the_plugin_names_the_plugin(tmp_path):
    if h5py.h5z.filter_avail(ECF):
        pytest.skip("Prophesee's ECF plugin is loaded here")
    path = write_metavision(tmp_path / "ecf.hdf5", reference(200), filter=ECF)
    for call in (lambda: load_events(path), lambda: list(iter_events(path))):
        with pytest.raises(ValueError) as info:
            call()
        msg = str(info.value)
        assert "ecf.hdf5" in msg and "/CD/events" in msg
        assert "HDF5 filter 36559 (ECF" in msg and "hdf5_ecf" in msg and "Prophesee" in msg
        assert "HDF5_PLUGIN_PATH" in msg


def test_metavision_geometry_and_sensor_size(tmp_path):
    ev = reference(50)
    path = write_metavision(tmp_path / "a.hdf5", ev)
    with pytest.raises(ValueError, match="declares a 64x48 sensor"):
        load_events(path, sensor_size=(640, 480))
    bare = write_metavision(tmp_path / "bare.hdf5", ev, geometry=None)
    with pytest.raises(ValueError, match="pass sensor_size"):
        load_events(bare)
    assert load_events(bare, sensor_size=SIZE).sensor_size == SIZE
    odd = write_metavision(tmp_path / "odd.hdf5", ev, geometry="1280 by 720")
    with pytest.raises(ValueError, match="geometry='1280 by 720' is not 'WIDTHxHEIGHT'"):
        load_events(odd)
    small = write_metavision(tmp_path / "small.hdf5", ev, geometry="32x48")
    with pytest.raises(ValueError, match="small.hdf5"):  # x up to 63 on a 32-wide sensor
        load_events(small)


def test_metavision_records_without_the_fields_are_named(tmp_path):
    path = tmp_path / "a.hdf5"
    with h5py.File(path, "w") as f:
        f.attrs["geometry"] = "64x48"
        f["CD/events"] = np.zeros(4, [("x", "<u2"), ("y", "<u2"), ("t", "<i8")])
    with pytest.raises(ValueError, match=r"fields \('x', 'y', 'p', 't'\).*\('x', 'y', 't'\)"):
        load_events(path)


# ------------------------------------------------------------------ raw_events


def exact_us(seconds) -> list[int]:
    """round(s * 10**6) of each float's exact value, ties to even (Python's round)."""
    return [round(Fraction(float(s)) * 10**6) for s in seconds]


def test_raw_events_float_seconds_are_the_nearest_microsecond(tmp_path):
    ev = reference(2000, t0=1_000_000)  # a recording's own clock from 1 s
    # the float nearest to each whole-microsecond time, as a writer stores it
    seconds = ev["t"] / 1e6
    trunc = (seconds * 1e6).astype(np.int64)
    assert np.any(trunc != ev["t"])  # truncation would be wrong for some events
    path = write_raw_events(tmp_path / "raw.h5", seconds, ev)
    assert sniff_format(path) == "hdf5"
    out = load_events(path, sensor_size=SIZE)
    assert out.metadata["format"] == "raw-events-hdf5" and out.metadata["time_unit"] == "s"
    np.testing.assert_array_equal(out.events, ev)
    np.testing.assert_array_equal(
        np.concatenate(list(iter_events(path, chunk_events=333, sensor_size=SIZE))), ev
    )
    t0 = int(ev["t"][500]) + 0.25
    part = load_events(path, sensor_size=SIZE, t_range_us=(t0, None)).events
    np.testing.assert_array_equal(part, ev[ev["t"] > int(ev["t"][500])])
    unix = reference(2000)  # absolute Unix µs: float64 seconds still resolve 0.24 µs
    path = write_raw_events(tmp_path / "unix.h5", unix["t"] / 1e6, unix)
    np.testing.assert_array_equal(load_events(path, sensor_size=SIZE).events, unix)


def test_raw_events_ties_and_near_ties_round_exactly():
    # exact half microseconds (dyadic: 2**-7 s = 7812.5 us), their neighbours one ulp away,
    # and values just beside a half where the float product t * 1e6 lands on the other side
    halves = np.array([2.0**-7, 3 * 2.0**-7, 1 + 2.0**-7, 2.0**-21, 0.5e-6, 1.5e-6, 2.5e-6])
    near = np.concatenate([np.nextafter(halves, 0), halves, np.nextafter(halves, 1)])
    rng = np.random.default_rng(3)
    random = rng.uniform(0, 5e3, 20_000)
    big = 1.6e9 + rng.uniform(0, 1, 2000)  # Unix seconds: 0.24 us float spacing
    for t in (near, random, big, np.float32(random[:500])):
        got = time_to_us(t, "s", name="t")
        assert got.dtype == np.int64
        assert got.tolist() == exact_us(t)
    assert time_to_us(np.array([7812.5]), "us", name="t").tolist() == [7812]  # tie to even
    assert time_to_us(np.array([7813.5]), "us", name="t").tolist() == [7814]
    assert time_to_us(np.array([-1.0000005]), "s", name="t").tolist() == exact_us([-1.0000005])


@pytest.mark.parametrize(
    "t, match",
    [
        (np.array([0.0, np.nan]), r"non-finite time: t\[1\] = nan"),
        (np.array([np.inf]), "non-finite"),
        (np.array([1e13]), "overflow int64"),
    ],
)
def test_raw_events_bad_times_are_named(tmp_path, t, match):
    ev = reference(len(t))
    path = write_raw_events(tmp_path / "raw.h5", t, ev)
    with pytest.raises(ValueError, match=match):
        load_events(path, sensor_size=SIZE)


def test_raw_events_integer_times_need_a_unit(tmp_path):
    ev = reference(100, t0=1000)
    path = write_raw_events(tmp_path / "raw.h5", ev["t"], ev)
    with pytest.raises(ValueError, match=r"holds int64 values.*pass time_unit='us'"):
        load_events(path, sensor_size=SIZE)
    np.testing.assert_array_equal(load_events(path, sensor_size=SIZE, time_unit="us").events, ev)
    ms = write_raw_events(tmp_path / "ms.h5", ev["t"] // 1000, ev)
    got = load_events(ms, sensor_size=SIZE, time_unit="ms").events
    np.testing.assert_array_equal(got["t"], ev["t"] // 1000 * 1000)
    with pytest.raises(ValueError, match="time_unit must be one of"):
        load_events(path, sensor_size=SIZE, time_unit="fortnights")
    flash = tmp_path / "f.h5"
    from flash_jax.readers import save_events

    save_events(flash, ev, sensor_size=SIZE)
    with pytest.raises(TypeError, match="time_unit"):
        list(iter_events(flash, time_unit="us"))


def test_raw_events_missing_or_unequal_datasets(tmp_path):
    ev = reference(10)
    path = write_raw_events(tmp_path / "raw.h5", ev["t"] / 1e6, ev)
    with h5py.File(path, "a") as f:
        del f["raw_events/p"]
    with pytest.raises(ValueError, match="missing dataset /raw_events/p"):
        load_events(path, sensor_size=SIZE)
    with h5py.File(path, "a") as f:
        f["raw_events/p"] = np.ones(9, bool)
    with pytest.raises(ValueError, match="unequal lengths"):
        load_events(path, sensor_size=SIZE)


# ------------------------------------------------------------------ anything else


def test_an_unknown_hdf5_layout_lists_what_it_holds_and_what_is_read(tmp_path):
    path = tmp_path / "mvsec.hdf5"
    with h5py.File(path, "w") as f:
        f["davis/left/events"] = np.zeros((3, 4))
        f["davis/left/image_raw"] = np.zeros((1, 2, 2))
    with pytest.raises(ValueError) as info:
        load_events(path, sensor_size=(346, 260))
    msg = str(info.value)
    assert "mvsec.hdf5" in msg and "'davis/left/events'" in msg and "'davis/left/image_raw'" in msg
    for layout in ("flash_jax event file", "DSEC", "raw_events", "Prophesee Metavision HDF5"):
        assert layout in msg
    with pytest.raises(ValueError, match="davis/left/events"):
        list(iter_events(path, sensor_size=(346, 260)))
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "someone.elses"
        f["events/t"] = np.arange(3)
    with pytest.raises(
        ValueError, match=r"format attribute 'someone\.elses'.*'events/t'.*raw_events"
    ):
        load_events(other)
