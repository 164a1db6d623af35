"""The one ``t_range_us`` rule, per reader format: keep ``t0 <= t < t1`` on the exact bound.

Every format's file holds events at every microsecond around the bounds
(``t0 - 1``, ``t0``, ``t0 + 1``, ...); each bound is given as an int, as
floats just below/above an integer, and as Fraction, Decimal and numpy
scalars. The reference keeps ``Fraction(t) >= Fraction(bound)`` in Python
integers (no code shared with the readers).
"""

from __future__ import annotations

from decimal import Decimal
from fractions import Fraction

import h5py
import numpy as np
import pytest

from flash_jax.events import EVENT_DTYPE, make_events
from flash_jax.readers import iter_events, load_events, save_events

SIZE = (64, 48)
BASE = 16_000_000  # inside every format's clock (EVT3 wraps at 2**24 µs: crossed below)


def dense_events(base=BASE, n_us=40, per_us=2, seed=0):
    """``per_us`` events at every µs of ``[base, base + n_us)``."""
    rng = np.random.default_rng(seed)
    t = np.repeat(base + np.arange(n_us), per_us)
    n = len(t)
    return make_events(
        t,
        rng.integers(0, SIZE[0], n),
        rng.integers(0, SIZE[1], n),
        rng.integers(0, 2, n),
        sensor_size=SIZE,
    )


def _faery():
    return pytest.importorskip("faery", reason="faery (flash-jax[prophesee]) is not installed")


def _faery_events(ev):
    faery = _faery()
    out = np.zeros(len(ev), faery.EVENTS_DTYPE)
    out["t"], out["x"], out["y"], out["on"] = ev["t"], ev["x"], ev["y"], ev["p"].astype(bool)
    return out


def write_h5(path, ev):
    return save_events(path.with_suffix(".h5"), ev, sensor_size=SIZE), {}


def write_dsec(path, ev):
    path = path.with_suffix(".h5")
    offset = int(ev["t"][0]) - 7
    t_rel = ev["t"] - offset
    with h5py.File(path, "w") as f:
        for c, data in (("t", t_rel.astype(np.uint32)), ("x", ev["x"]), ("y", ev["y"])):
            f[f"events/{c}"] = data
        f["events/p"] = ev["p"].astype(np.uint8)
        f["t_offset"] = np.int64(offset)
        n_ms = int(t_rel[-1] // 1000) + 1
        f["ms_to_idx"] = np.searchsorted(t_rel, np.arange(n_ms) * 1000).astype(np.uint64)
    return path, {"sensor_size": SIZE}


def write_npy(path, ev):
    np.save(path.with_suffix(".npy"), ev)
    return path.with_suffix(".npy"), {"sensor_size": SIZE}


def write_npz(path, ev):
    np.savez(path.with_suffix(".npz"), events=ev, sensor_size=np.array(SIZE))
    return path.with_suffix(".npz"), {}


def write_text(path, ev):
    lines = [f"{t // 10**6}.{t % 10**6:06d} {x} {y} {p}" for t, x, y, p in ev.tolist()]
    path = path.with_suffix(".txt")
    path.write_text(f"{SIZE[0]} {SIZE[1]}\n" + "\n".join(lines) + "\n")
    return path, {}


def write_parquet(path, ev):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    path = path.with_suffix(".parquet")
    pq.write_table(pa.table({c: ev[c] for c in "txyp"}), path, row_group_size=9)
    return path, {"sensor_size": SIZE}


def write_evt(version):
    def write(path, ev):
        faery = _faery()
        path = path.with_suffix(".raw")
        with faery.evt.Encoder(str(path), version, False, SIZE, True) as enc:
            enc.write({"events": _faery_events(ev)})
        return path, {}

    return write


def write_dat(path, ev):
    faery = _faery()
    rec = np.zeros(len(ev), [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
    rec["t"], rec["x"], rec["y"], rec["payload"] = ev["t"], ev["x"], ev["y"], ev["p"]
    path = path.with_suffix(".dat")
    with faery.dat.Encoder(str(path), "dat2", "cd", False, SIZE) as enc:
        enc.write(rec)
    return path, {}


def write_es(path, ev):
    faery = _faery()
    path = path.with_suffix(".es")
    stored = _faery_events(ev)
    stored["y"] = SIZE[1] - 1 - stored["y"]  # Event Stream counts rows from the bottom
    with faery.es.Encoder(str(path), "dvs", False, SIZE) as enc:
        enc.write(stored)
    return path, {}


def write_aedat4(path, ev):
    faery = _faery()
    pytest.importorskip("aedat", reason="aedat (flash-jax[aedat]) is not installed")
    path = path.with_suffix(".aedat4")
    faery.events_stream_from_array(_faery_events(ev), dimensions=SIZE).to_file(path)
    return path, {}


def write_rosbag(path, ev):
    pytest.importorskip("rosbags", reason="rosbags (flash-jax[rosbag]) is not installed")
    from rosbags.rosbag1 import Writer

    from flash_jax.readers.rosbag import event_typestore

    store = event_typestore()
    msgtype = "dvs_msgs/msg/EventArray"
    Event, Header = store.types["dvs_msgs/msg/Event"], store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    path = path.with_suffix(".bag")
    with Writer(path) as writer:
        conn = writer.add_connection("/events", msgtype, typestore=store)
        for seq, part in enumerate(np.array_split(ev, 3)):
            items = [
                Event(
                    x=int(e["x"]),
                    y=int(e["y"]),
                    ts=Time(sec=int(e["t"]) // 10**6, nanosec=int(e["t"]) % 10**6 * 1000),
                    polarity=bool(e["p"]),
                )
                for e in part
            ]
            header = Header(seq=seq, stamp=Time(sec=0, nanosec=0), frame_id="cam")
            msg = store.types[msgtype](header=header, height=SIZE[1], width=SIZE[0], events=items)
            writer.write(conn, 10**9 * (seq + 1), store.serialize_ros1(msg, msgtype))
    return path, {}


def write_raw_events_h5(path, ev):
    path = path.with_suffix(".h5")
    with h5py.File(path, "w") as f:
        f["raw_events/t"] = ev["t"] / 1e6  # float seconds, read back as the nearest µs
        for c in "xyp":
            f[f"raw_events/{c}"] = ev[c].astype(np.int32)
    return path, {"sensor_size": SIZE}


def write_metavision(path, ev):
    rec = np.zeros(len(ev), [("x", "<u2"), ("y", "<u2"), ("p", "<i2"), ("t", "<i8")])
    for c in "txyp":
        rec[c] = ev[c]
    path = path.with_suffix(".hdf5")
    with h5py.File(path, "w") as f:
        f.attrs["geometry"] = f"{SIZE[0]}x{SIZE[1]}"
        f.create_dataset("CD/events", data=rec, chunks=(7,), compression="gzip")
    return path, {}


WRITERS = {
    "hdf5": write_h5,
    "dsec": write_dsec,
    "npy": write_npy,
    "npz": write_npz,
    "text": write_text,
    "parquet": write_parquet,
    "evt2": write_evt("evt2"),
    "evt3": write_evt("evt3"),
    "dat": write_dat,
    "es": write_es,
    "aedat4": write_aedat4,
    "rosbag": write_rosbag,
    "raw_events": write_raw_events_h5,
    "metavision": write_metavision,
}

T0 = BASE + 10
T1 = BASE + 25


def bound_forms(t):
    """The same or nearby bounds in every numeric form a user may pass."""
    return [
        t,
        np.int64(t),
        t - 0.3,
        t + 0.3,
        t + 0.5,
        np.float32(t),  # 16_000_010 is exact in float32
        Fraction(10 * t + 7, 10),
        Fraction(10 * t - 7, 10),
        Decimal(f"{t}.000000000000000000001"),  # beyond float precision: still above t
        Decimal(f"{t - 1}.999999999999999999999"),  # just below t
        np.longdouble(t) + np.longdouble(0.25),
    ]


def keep_reference(ev, lo, hi):
    """Events with ``lo <= t < hi`` compared as exact rationals, one by one."""

    def exact(b):
        if isinstance(b, np.floating):
            return Fraction(*b.as_integer_ratio())
        return Fraction(b)  # int, float, Fraction and Decimal are exact in Fraction

    lo_q = None if lo is None else exact(lo)
    hi_q = None if hi is None else exact(hi)
    keep = [
        (lo_q is None or Fraction(int(t)) >= lo_q) and (hi_q is None or Fraction(int(t)) < hi_q)
        for t in ev["t"]
    ]
    return ev[np.array(keep, dtype=bool)]


@pytest.mark.parametrize("fmt", list(WRITERS))
def test_time_range_is_exact_per_format(tmp_path, fmt):
    ev = dense_events()
    path, kwargs = WRITERS[fmt](tmp_path / "rec", ev)
    whole = load_events(path, **kwargs).events
    np.testing.assert_array_equal(whole, ev)  # the file holds exactly these events
    ranges = [(lo, None) for lo in bound_forms(T0)] + [(None, hi) for hi in bound_forms(T1)]
    ranges += [(T0 + 0.7, T1 - 0.7), (T0 - 1, T0 + 1), (T0 + 0.5, T0 + 0.5)]
    for lo, hi in ranges:
        want = keep_reference(ev, lo, hi)
        got = load_events(path, t_range_us=(lo, hi), **kwargs).events
        np.testing.assert_array_equal(got, want, err_msg=f"{fmt} {lo!r} {hi!r}")
        parts = list(iter_events(path, chunk_events=5, t_range_us=(lo, hi), **kwargs))
        streamed = np.concatenate(parts) if parts else np.empty(0, EVENT_DTYPE)
        np.testing.assert_array_equal(streamed, want, err_msg=f"{fmt} iter {lo!r} {hi!r}")


def test_fractional_start_drops_the_event_at_its_floor(tmp_path):
    # The case: an event at ...950 must not be kept for t0 = ...950.7.
    ev = dense_events(base=1_600_000_000_000_940, n_us=20, per_us=1)
    path = save_events(tmp_path / "a.h5", ev, sensor_size=SIZE)
    for t0 in (Fraction(16_000_000_000_009_507, 10), Decimal("1600000000000950.7")):
        got = load_events(path, t_range_us=(t0, None)).events
        assert int(got["t"][0]) == 1_600_000_000_000_951, t0


def test_bounds_beyond_2_53_are_exact(tmp_path):
    base = 2**60
    ev = dense_events(base=base, n_us=8, per_us=1)
    path = save_events(tmp_path / "a.h5", ev, sensor_size=SIZE)
    # longdouble holds 2**60 + 3.25 exactly where float64 would round it to 2**60 + 3 or 4.
    lo = np.longdouble(base + 3) + np.longdouble(0.25)
    if lo == np.longdouble(base + 3):
        pytest.skip("numpy.longdouble is float64 on this platform")
    got = load_events(path, t_range_us=(lo, None)).events
    assert got["t"].tolist() == [base + k for k in range(4, 8)]
    got = load_events(path, t_range_us=(None, Decimal(f"{base + 3}.000000000000000000001"))).events
    assert got["t"].tolist() == [base + k for k in range(4)]


def test_bounds_outside_int64_keep_all_or_nothing(tmp_path):
    ev = dense_events(n_us=5, per_us=1)
    path = save_events(tmp_path / "a.h5", ev, sensor_size=SIZE)
    for lo, hi, n in [
        (-1e30, 1e30, 5),
        (1e30, None, 0),
        (None, -(2**70), 0),
        (Decimal("-1e999999"), Decimal("1e999999"), 5),
        (Decimal("1e-999999"), None, 5),
    ]:
        assert len(load_events(path, t_range_us=(lo, hi)).events) == n, (lo, hi)


@pytest.mark.parametrize(
    "bound, error",
    [
        (float("nan"), ValueError),
        (np.float32("inf"), ValueError),
        (Decimal("NaN"), ValueError),
        (Decimal("sNaN"), ValueError),
        (Decimal("-Infinity"), ValueError),
        (np.True_, TypeError),
        (False, TypeError),
        (1 + 0j, TypeError),
        (b"5", TypeError),
    ],
    ids=repr,
)
def test_non_finite_and_non_number_bounds_name_the_argument(tmp_path, bound, error):
    path = save_events(tmp_path / "a.h5", dense_events(n_us=3), sensor_size=SIZE)
    with pytest.raises(error, match=r"t_range_us\[1\]"):
        load_events(path, t_range_us=(None, bound))
    with pytest.raises(error, match=r"t_range_us\[0\]"):
        iter_events(path, t_range_us=(bound, None))
