"""load_events / iter_events contracts across formats, DSEC with Blosc, issue-15 input checks."""

from __future__ import annotations

import subprocess
import sys
import zipfile

import h5py
import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from flash_jax.events import make_events
from flash_jax.readers import iter_events, load_events, save_events

PHASES = [Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink]
SENSOR = (346, 260)


def random_events(n=3000, seed=0, sensor=SENSOR, t0=1_600_000_000_000_000, span=3_000_000):
    rng = np.random.default_rng(seed)
    t = t0 + np.sort(rng.integers(0, span, n))
    return make_events(
        t,
        rng.integers(0, sensor[0], n),
        rng.integers(0, sensor[1], n),
        rng.integers(0, 2, n),
        sensor_size=sensor,
    )


def write_dsec(path, ev, t_offset, *, compression=None):
    t_rel = ev["t"] - t_offset
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        kw = dict(chunks=(min(512, len(ev)),), **compression) if compression is not None else {}
        g.create_dataset("t", data=t_rel.astype(np.uint32), **kw)
        g.create_dataset("x", data=ev["x"], **kw)
        g.create_dataset("y", data=ev["y"], **kw)
        g.create_dataset("p", data=ev["p"].astype(np.uint8), **kw)
        f["t_offset"] = np.int64(t_offset)
        n_ms = int(t_rel[-1] // 1000) + 1
        f["ms_to_idx"] = np.searchsorted(t_rel, np.arange(n_ms) * 1000).astype(np.uint64)
    return path


def files_of_every_format(tmp_path, ev):
    """(path, kwargs) for every format the base install (plus the test extras) writes."""
    out = []
    out.append((save_events(tmp_path / "a.h5", ev, sensor_size=SENSOR), {}))
    dsec_ev = ev.copy()
    out.append(
        (write_dsec(tmp_path / "dsec.h5", dsec_ev, int(ev["t"][0])), {"sensor_size": SENSOR})
    )
    np.save(tmp_path / "a.npy", ev)
    out.append((tmp_path / "a.npy", {"sensor_size": SENSOR}))
    np.savez(tmp_path / "a.npz", events=ev, sensor_size=np.array(SENSOR))
    out.append((tmp_path / "a.npz", {}))
    lines = [f"{t // 10**6}.{t % 10**6:06d} {x} {y} {p}" for t, x, y, p in ev.tolist()]
    (tmp_path / "a.txt").write_text("346 260\n" + "\n".join(lines) + "\n")
    out.append((tmp_path / "a.txt", {}))
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.table({c: ev[c] for c in "txyp"})
        pq.write_table(table, tmp_path / "a.parquet", row_group_size=700)
        out.append((tmp_path / "a.parquet", {"sensor_size": SENSOR}))
    except ImportError:
        pass
    return out


@settings(max_examples=12, deadline=None, phases=PHASES)
@given(st.integers(1, 4000), st.sampled_from([None, (0.5, None), (None, 0), (1.7, 2.2)]))
def test_iter_events_concatenates_to_load_events(tmp_path_factory, chunk, frac_range):
    tmp = tmp_path_factory.mktemp("fmt")
    ev = random_events()
    for path, kwargs in files_of_every_format(tmp, ev):
        t_range = None
        if frac_range is not None:
            t0 = None if frac_range[0] is None else int(ev["t"][0]) + frac_range[0] * 1e6
            t1 = None if frac_range[1] is None else int(ev["t"][0]) + frac_range[1] * 1e6
            t_range = (t0, t1)
        whole = load_events(path, t_range_us=t_range, **kwargs).events
        parts = list(iter_events(path, chunk_events=chunk, t_range_us=t_range, **kwargs))
        got = np.concatenate(parts) if parts else whole[:0]
        np.testing.assert_array_equal(got, whole, err_msg=str(path))
        assert all(len(p) == chunk for p in parts[:-1]), path
        lo = -np.inf if t_range is None or t_range[0] is None else t_range[0]
        hi = np.inf if t_range is None or t_range[1] is None else t_range[1]
        np.testing.assert_array_equal(whole, ev[(ev["t"] >= lo) & (ev["t"] < hi)])


def test_iter_events_argument_errors_are_immediate(tmp_path):
    path = save_events(tmp_path / "a.h5", random_events(10), sensor_size=SENSOR)
    for bad in (0, 2.5, True, "10"):
        with pytest.raises((TypeError, ValueError), match="chunk_events"):
            iter_events(path, chunk_events=bad)
    with pytest.raises(FileNotFoundError):
        iter_events(tmp_path / "missing.h5")


@pytest.mark.parametrize(
    "bounds, error, match",
    [
        ((float("nan"), None), ValueError, r"t_range_us\[0\]"),
        ((None, "5"), TypeError, r"t_range_us\[1\]"),
        ((True, None), TypeError, r"t_range_us\[0\]"),
        ("0,5", TypeError, "pair"),
        ((5, 1), ValueError, "t0 <= t1"),
    ],
)
def test_bad_time_ranges_name_the_argument(tmp_path, bounds, error, match):
    path = save_events(tmp_path / "a.h5", random_events(10), sensor_size=SENSOR)
    with pytest.raises(error, match=match):
        load_events(path, t_range_us=bounds)


def test_fractional_time_range_is_exact_not_truncated(tmp_path):
    ev = random_events(200)
    path = save_events(tmp_path / "a.h5", ev, sensor_size=SENSOR)
    t0 = int(ev["t"][50])
    got = load_events(path, t_range_us=(t0 + 0.7, None)).events
    # t >= t0 + 0.7 excludes t == t0 (truncating to t0 would keep it).
    assert got["t"].min() > t0
    np.testing.assert_array_equal(got, ev[ev["t"] > t0])


def test_dsec_blosc_is_read_with_hdf5plugin(tmp_path):
    hdf5plugin = pytest.importorskip("hdf5plugin", reason="hdf5plugin (flash-jax[readers]) absent")
    ev = random_events(2000, sensor=(640, 480))
    path = write_dsec(tmp_path / "events.h5", ev, int(ev["t"][0]), compression=hdf5plugin.Blosc())
    with h5py.File(path, "r") as f:
        assert 32001 in f["events/t"]._filters or "32001" in f["events/t"]._filters
    out = load_events(path, sensor_size=(640, 480))
    np.testing.assert_array_equal(out.events, ev)
    parts = list(iter_events(path, chunk_events=300, sensor_size=(640, 480)))
    np.testing.assert_array_equal(np.concatenate(parts), ev)


def test_dsec_blosc_without_the_plugin_names_filter_and_package(tmp_path):
    hdf5plugin = pytest.importorskip("hdf5plugin", reason="hdf5plugin absent: cannot write Blosc")
    ev = random_events(500, sensor=(640, 480))
    path = write_dsec(tmp_path / "events.h5", ev, int(ev["t"][0]), compression=hdf5plugin.Blosc())
    # A fresh interpreter in which hdf5plugin cannot be imported and no plugin path is set.
    code = (
        "import sys; sys.modules['hdf5plugin'] = None\n"
        "from flash_jax.readers import load_events\n"
        f"load_events({str(path)!r}, sensor_size=(640, 480))\n"
    )
    env = {"HDF5_PLUGIN_PATH": str(tmp_path / "none"), "PATH": "/usr/bin:/bin"}
    import os

    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert run.returncode != 0
    assert "HDF5 filter 32001 (Blosc" in run.stderr and "pip install hdf5plugin" in run.stderr


@pytest.mark.parametrize("value", [b"abc", "abc", 1.5, [1, 2]])
def test_dsec_bad_t_offset_names_file_and_field(tmp_path, value):
    ev = random_events(50, sensor=(640, 480))
    path = write_dsec(tmp_path / "events.h5", ev, int(ev["t"][0]))
    with h5py.File(path, "a") as f:
        del f["t_offset"]
        f["t_offset"] = value
    with pytest.raises(ValueError, match=r"events\.h5: /t_offset must be one integer"):
        load_events(path, sensor_size=(640, 480))


def test_npz_sensor_size_as_strings_is_an_error(tmp_path):
    ev = random_events(20)
    np.savez(tmp_path / "s.npz", events=ev, sensor_size=np.array(["346", "260"]))
    with pytest.raises(ValueError, match=r"s\.npz: the 'sensor_size' array must hold two integers"):
        load_events(tmp_path / "s.npz")
    np.savez(tmp_path / "f.npz", events=ev, sensor_size=np.array([346.7, 260]))
    with pytest.raises(ValueError, match="two integers"):
        load_events(tmp_path / "f.npz")


@pytest.mark.parametrize("sort", [1, "yes", None])
def test_sort_must_be_bool_in_readers(tmp_path, sort):
    path = save_events(tmp_path / "a.h5", random_events(10), sensor_size=SENSOR)
    with pytest.raises(TypeError, match="sort"):
        load_events(path, sort=sort)


def test_zip_of_npy_is_still_npz(tmp_path):
    ev = random_events(20)
    path = tmp_path / "arrays.zip"
    np.savez(tmp_path / "x.npz", events=ev, sensor_size=np.array(SENSOR))
    (tmp_path / "x.npz").rename(path)
    assert zipfile.is_zipfile(path)
    np.testing.assert_array_equal(load_events(path).events, ev)
