"""The streaming Localizer, its sources and ``flash-vpr localize``.

The contract: any packetisation of a stream (random split points, empty and
single-event packets, packets spanning many windows), pushed and flushed,
gives exactly the frames and start times of the offline
:func:`flash_jax.packed_frames` on the whole stream, and the matches of the
offline search, which the Fraction reference of ``tests/reference.py`` checks
independently. Small sensors (32x16 -> 16x8 frames, 4 words) keep it fast.
"""

from __future__ import annotations

import csv
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference import reference_match, reference_top1

import flash_jax as fj
from flash_jax import EVENT_DTYPE, FrameConfig, Localizer, LocalizerOverload
from flash_jax.online import CameraSource, event_chunks, paced_packets

SENSOR = (32, 16)
FRAME = (16, 8)


def _stream(rng, n, t_max, *, t0=0):
    t = np.sort(rng.integers(t0, t0 + t_max, n))
    return fj.make_events(
        t,
        rng.integers(0, SENSOR[0], n),
        rng.integers(0, SENSOR[1], n),
        rng.integers(0, 2, n),
        sensor_size=SENSOR,
    )


@pytest.fixture(scope="module")
def db():
    rng = np.random.default_rng(1)
    ev = _stream(rng, 1500, 40_000)
    positions = fj.Positions(
        times_us=[0.0, 40_000.0], values=[[0.0, 0.0], [4.0, 2.0]], kind="metres"
    )
    return fj.ReferenceDatabase.from_events(
        ev, "1ms", sensor_size=SENSOR, frame_size=FRAME, positions=positions
    )


def _config(window):
    return FrameConfig(sensor_size=SENSOR, frame_size=FRAME, window_us=window)


def _run(loc, events, cuts):
    out = []
    for a, b in zip([0, *cuts], [*cuts, len(events)], strict=True):
        out += loc.push(events[a:b])
    return out + loc.flush()


def _offline(db, events, window, *, t_start=None, t_end=None):
    packed, starts = fj.packed_frames(
        events, window, sensor_size=SENSOR, frame_size=FRAME, t_start=t_start, t_end=t_end
    )
    return packed, starts


def _check_against_offline(db, ests, events, window, *, t_start=None, t_end=None):
    packed, starts = _offline(db, events, window, t_start=t_start, t_end=t_end)
    assert [e.window for e in ests] == list(range(len(packed)))
    assert np.array_equal(np.array([e.t_start_us for e in ests]), starts)
    assert np.array_equal(np.array([e.frame for e in ests]).reshape(packed.shape), packed)
    busy = np.bitwise_count(packed).sum(axis=1) > 0
    assert [e.empty for e in ests] == (~busy).tolist()
    assert [e.active_pixels for e in ests] == np.bitwise_count(packed).sum(axis=1).tolist()
    if busy.any():
        idx, score = reference_top1(packed[busy], db.packed, rac=True)
        got = [e for e in ests if not e.empty]
        assert [e.index for e in got] == idx.tolist()
        assert np.array_equal(np.array([e.score for e in got], np.float32), score)
    assert all(e.index == -1 and e.score == 0 for e in ests if e.empty)


# --------------------------------------------------------------------------- the contract


@st.composite
def streams(draw):
    n = draw(st.integers(0, 60))
    gaps = draw(
        st.lists(
            st.one_of(st.integers(0, 3), st.integers(0, 400), st.integers(2000, 6000)),
            min_size=n,
            max_size=n,
        )
    )
    t = 1000 + np.cumsum(np.array(gaps, dtype=np.int64))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    ev = fj.make_events(
        t,
        rng.integers(0, SENSOR[0], n),
        rng.integers(0, SENSOR[1], n),
        np.ones(n),
        sensor_size=SENSOR,
    )
    cuts = sorted(draw(st.lists(st.integers(0, n), max_size=12)))
    window = draw(st.sampled_from(["15.625us", "125us", Fraction(1000, 3), "1ms"]))
    t_start = draw(st.sampled_from([None, 1000, 900]))
    return ev, cuts, window, t_start


@pytest.mark.slow  # ~30 s: 60 packetisations, the first compiles each batch shape
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=streams())
def test_any_packetisation_gives_the_offline_frames_and_matches(db, case):
    ev, cuts, window, t_start = case
    loc = Localizer(
        db,
        window,
        frame_config=_config(window),
        layout="dense",
        t_start=t_start,
        keep_frames=True,
        max_empty_run=None,
    )
    ests = _run(loc, ev, cuts)
    if len(ev) == 0:
        assert ests == []
        return
    _check_against_offline(db, ests, ev, window, t_start=t_start)
    stats = loc.stats()
    assert stats.windows == len(ests) == stats.estimates
    assert stats.searched == sum(not e.empty for e in ests)
    t0 = ev["t"][0] if t_start is None else t_start
    end = math.ceil(t0 + len(ests) * fj.as_window_us(window))
    assert stats.events == len(fj.events_between(ev, t0, end))


@pytest.mark.parametrize("layout", ["transposed", "auto"])
def test_layouts_and_batches_give_the_same_estimates(db, layout):
    ev = _stream(np.random.default_rng(5), 400, 30_000)
    ref = _run(Localizer(db, "0.5ms", frame_config=_config("0.5ms"), layout="dense"), ev, [100])
    for max_batch in (1, 3):
        loc = Localizer(
            db, "0.5ms", frame_config=_config("0.5ms"), layout=layout, max_batch=max_batch
        )
        got = _run(loc, ev, [7, 7, 150, 399])
        assert [(e.window, e.index, e.score) for e in got] == [
            (e.window, e.index, e.score) for e in ref
        ]
        assert max(loc.stats().batch_sizes) <= max_batch


def test_top_k_and_positions(db):
    ev = _stream(np.random.default_rng(6), 300, 20_000)
    loc = Localizer(db, "1ms", frame_config=_config("1ms"), k=3, layout="transposed")
    ests = _run(loc, ev, [50, 51, 200])
    packed, _ = _offline(db, ev, "1ms")
    busy = np.bitwise_count(packed).sum(axis=1) > 0
    want, _, _, _ = reference_match(packed[busy], db.packed, rac=True, k=3)
    got = [e for e in ests if not e.empty]
    assert np.array_equal(np.array([e.indices for e in got]), want)
    assert [e.index for e in got] == want[:, 0].tolist()
    for e in got:
        assert np.array_equal(e.position, db.positions[e.index])


@pytest.mark.parametrize("kind", ["HybridIndex", "DenseIndex", "TransposedIndex"])
def test_any_index_as_input_and_no_rac(db, kind):
    ev = _stream(np.random.default_rng(7), 200, 10_000)
    index = getattr(fj, kind).build(db.packed, frame_size=FRAME)
    loc = Localizer(index, "1ms", frame_config=_config("1ms"), rac=False)
    ests = _run(loc, ev, [30, 90])
    packed, _ = _offline(db, ev, "1ms")
    busy = np.bitwise_count(packed).sum(axis=1) > 0
    idx, score = reference_top1(packed[busy], db.packed, rac=False)
    assert [e.index for e in ests if not e.empty] == idx.tolist()
    assert all(e.position is None for e in ests)
    with pytest.raises(TypeError, match="rac"):
        Localizer(index, "1ms", frame_config=_config("1ms"), rac="no")
    with pytest.raises(ValueError, match="words"):
        Localizer(index, "1ms")  # the default 86x65 config does not fit this index


# --------------------------------------------------------------------------- stream rules


def _ev(ts, sensor=SENSOR):
    ts = np.asarray(ts)
    return fj.make_events(ts, ts % sensor[0], ts % sensor[1], np.ones(len(ts)), sensor_size=sensor)


def test_window_closes_only_when_a_later_event_arrives(db):
    loc = Localizer(db, "100us", frame_config=_config("100us"))
    assert loc.push(_ev([0, 50])) == []  # window 0 still open
    assert loc.push(_ev([99])) == []  # its last microsecond: still open (t=99 may repeat)
    assert loc.push(_ev([99])) == []
    first = loc.push(_ev([100]))
    assert [e.window for e in first] == [0]
    assert loc.open_window == 1
    # flush keeps window 1 only if it is complete, as offline: last event 150 -> t_end 151
    assert loc.push(_ev([150])) == []
    assert loc.flush() == []
    with pytest.raises(ValueError, match="flushed"):
        loc.push(_ev([500]))


def test_flush_with_t_end_and_t_start_without_events(db):
    loc = Localizer(db, "100us", frame_config=_config("100us"), t_start=0)
    ests = loc.flush(t_end=450)
    packed, starts = _offline(db, np.empty(0, EVENT_DTYPE), "100us", t_start=0, t_end=450)
    assert [e.t_start_us for e in ests] == starts.tolist() and len(packed) == 4
    assert all(e.empty for e in ests)
    assert Localizer(db, "100us", frame_config=_config("100us")).flush() == []


def test_out_of_order_packets_name_both_timestamps(db):
    loc = Localizer(db, "100us", frame_config=_config("100us"))
    ests = loc.push(_ev([0, 10, 250]))
    with pytest.raises(ValueError, match=r"t=150 us .* starts at 200 us .*t=250 us"):
        loc.push(_ev([150]))
    # older than the newest event but inside the open window: sorted in, as offline
    ests += loc.push(_ev([220]))
    ests += loc.push(_ev([300])) + loc.flush()
    packed, _ = _offline(db, _ev([0, 10, 220, 250, 300]), "100us")
    assert np.array_equal(
        np.array([e.active_pixels for e in ests]), np.bitwise_count(packed).sum(1)
    )


def test_events_before_t_start_are_ignored_as_offline(db):
    ev = _ev([5, 40, 120, 130, 260, 399])
    loc = Localizer(db, "100us", frame_config=_config("100us"), t_start=100, keep_frames=True)
    ests = _run(loc, ev, [1, 3])
    _check_against_offline(db, ests, ev, "100us", t_start=100)


def test_a_gap_of_an_hour_is_bounded(db):
    hour = 3_600_000_000
    ev = _ev([0, 10, hour, hour + 200])
    loc = Localizer(db, "0.125ms", frame_config=_config("0.125ms"), max_empty_run=100)
    ests = _run(loc, ev, [2])
    n_windows = (hour + 201) // 125
    stats = loc.stats()
    assert stats.windows == n_windows
    assert len(ests) == 1 + 100 + 1  # window 0, 100 empty ones, the window at the hour
    assert ests[-1].window == hour // 125 and not ests[-1].empty
    assert stats.skipped_empty == n_windows - 2 - 100
    assert ests[-1].t_start_us == float(hour)


@pytest.mark.parametrize("cuts", [[], [2]])
def test_gaps_longer_than_a_start_grid_keep_exact_starts(db, cuts):
    # 15.625 us = 125/8: starts are whole microseconds every 8 windows only; the gap
    # spans more than SPAN_WINDOWS windows, so starts come from several rebased grids
    ev = _ev([3, 40, 2_100_003, 2_100_004, 2_500_000])
    assert (2_500_000 * 8) // 125 > 2 * fj.online.SPAN_WINDOWS
    loc = Localizer(
        db, "15.625us", frame_config=_config("15.625us"), keep_frames=True, max_empty_run=None
    )
    ests = _run(loc, ev, cuts)
    _check_against_offline(db, ests, ev, "15.625us")


def test_localize_help_has_an_example(capsys):
    from flash_jax.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["localize", "--help"])
    assert exc.value.code == 0
    assert "flash-vpr localize" in capsys.readouterr().out.split("Example:")[1]


def test_overload_raise_keeps_the_packet_and_drop_oldest_counts(db):
    ev = _stream(np.random.default_rng(8), 200, 5_000)  # ~all 0.125 ms windows busy
    loc = Localizer(db, "125us", frame_config=_config("125us"), max_pending=5)
    with pytest.raises(LocalizerOverload, match="max_pending=5"):
        loc.push(ev)
    assert loc.open_window == 0 and loc.stats().windows == 0  # nothing consumed
    assert loc.t_start is None
    got = []
    for i in range(0, len(ev), 3):  # small packets keep up
        got += loc.push(ev[i : i + 3])
    got += loc.flush()
    ref = _run(Localizer(db, "125us", frame_config=_config("125us")), ev, [])
    assert [(e.window, e.index) for e in got] == [(e.window, e.index) for e in ref]

    loc = Localizer(
        db, "125us", frame_config=_config("125us"), max_pending=5, overload="drop_oldest"
    )
    ests = loc.push(ev)
    closed = [e for e in ref if e.window < loc.open_window and not e.empty]
    assert [(e.window, e.index) for e in ests if not e.empty] == [
        (e.window, e.index) for e in closed[-5:]
    ]
    assert loc.stats().dropped_windows == len(closed) - 5


def test_statistics_are_consistent(db):
    ev = _stream(np.random.default_rng(9), 600, 30_000)
    loc = Localizer(db, "0.5ms", frame_config=_config("0.5ms"))
    ests = _run(loc, ev, list(range(20, 600, 20)))
    s = loc.stats()
    assert s.windows == len(ests)
    assert s.stream_s == pytest.approx(s.windows * 500e-6)
    assert s.real_time_factor == pytest.approx(s.stream_s / s.busy_s)
    assert s.windows_per_s == pytest.approx(s.windows / s.busy_s)
    lat = np.array([e.latency_s for e in ests if not e.empty])
    assert s.latency_max_s == lat.max()
    assert 0 < s.latency_p50_s <= s.latency_p99_s <= s.latency_max_s
    # histogram percentiles: at most one 1.7 % bin above the exact value
    assert np.quantile(lat, 0.5, method="inverted_cdf") <= s.latency_p50_s
    assert s.latency_p50_s <= np.quantile(lat, 0.5, method="inverted_cdf") * 1.02
    assert sum(k * v for k, v in s.batch_sizes.items()) == s.searched
    assert s.as_dict()["mean_batch"] == pytest.approx(s.searched / s.batches)


def test_packet_forms_and_bad_input(db):
    loc = Localizer(db, "100us", frame_config=_config("100us"))
    loc.push(([0, 5], [1, 2], [3, 4], [1, 0]))
    loc.push({"t": [7], "x": [0], "y": [0], "p": [True]})
    assert [e.active_pixels for e in loc.push(_ev([100]))] == [3]
    with pytest.raises(TypeError, match="packet"):
        loc.push("events")
    with pytest.raises(ValueError, match="outside the sensor"):
        loc.push(([200], [40], [0], [1]))
    with pytest.raises(ValueError, match="layout"):
        Localizer(db, layout="fast")
    with pytest.raises(ValueError, match="overload"):
        Localizer(db, overload="ignore")
    with pytest.raises(ValueError, match="max_pending"):
        Localizer(db, max_pending=0)
    with pytest.raises(TypeError, match="ReferenceDatabase or a search index"):
        Localizer(db.packed)
    with pytest.raises(ValueError, match="frames are"):
        Localizer(db, frame_config=FrameConfig(sensor_size=SENSOR, frame_size=(8, 8)))
    # t_start is checked exactly, as offline: no float round trip for large integers
    assert Localizer(db, t_start=2**62 + 1).t_start == 2**62 + 1
    with pytest.raises(ValueError, match="whole number"):
        Localizer(db, t_start=1.5)
    with pytest.raises(ValueError, match="int64"):
        Localizer(db, t_start=2.0**70)
    with pytest.raises(TypeError, match="t_start"):
        Localizer(db, t_start=True)


# --------------------------------------------------------------------------- sources


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now

    def sleep(self, s):
        assert s >= 0
        self.now += s


def test_replay_as_fast_as_possible_cuts_packets_on_stream_time():
    ev = _stream(np.random.default_rng(10), 500, 20_000, t0=777)
    packets = list(fj.replay(ev, packet_us=1000, speed=None))
    assert np.array_equal(np.concatenate(packets), ev)
    t0 = ev["t"][0]
    for p in packets:
        assert len(p) and len(set((p["t"] - t0) // 1000)) == 1  # one packet interval each


def test_replay_paces_and_coalesces_a_late_consumer():
    ev = _stream(np.random.default_rng(11), 400, 20_000)
    clock = FakeClock()
    seen = []
    for p in paced_packets(
        [ev[:150], ev[150:]], packet_us=1000, speed=2.0, clock=clock, sleep=clock.sleep
    ):
        # every event of the packet is due: stream time since t0 <= wall time * speed
        assert (p["t"][-1] - ev["t"][0]) <= clock.now * 2.0 * 1e6
        seen.append((clock.now, p))
        if len(seen) == 3:
            clock.now += 0.004  # the consumer stalls 4 ms: 8 ms of stream become due
    assert np.array_equal(np.concatenate([p for _, p in seen]), ev)
    spans = [(p["t"][-1] - ev["t"][0]) // 1000 - (p["t"][0] - ev["t"][0]) // 1000 for _, p in seen]
    assert spans[3] >= 5 and max(spans[:3]) == 0  # the backlog arrives as one packet
    assert clock.now == pytest.approx(
        (ev["t"][-1] - ev["t"][0]) // 1000 * 1e-3 / 2 + 0.0005, abs=5e-3
    )


def test_replay_of_a_file_equals_the_array(tmp_path):
    ev = _stream(np.random.default_rng(12), 300, 9_000)
    path = fj.save_events(tmp_path / "ev.h5", ev, sensor_size=SENSOR)
    a = list(fj.replay(path, packet_us="2ms", speed=None))
    b = list(fj.replay(ev, packet_us="2ms", speed=None))
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    with pytest.raises(ValueError, match="speed"):
        next(fj.replay(ev, speed=0))


def test_event_chunks_stream_a_file_when_the_sensor_size_is_known(tmp_path):
    ev = _stream(np.random.default_rng(13), 500, 9_000)
    path = fj.save_events(tmp_path / "ev.h5", ev, sensor_size=SENSOR)
    chunks, size = event_chunks(path, sensor_size=SENSOR, chunk_events=64)
    chunks = list(chunks)
    assert size == tuple(SENSOR)
    assert len(chunks) == -(-len(ev) // 64) and max(len(c) for c in chunks) == 64
    assert np.array_equal(np.concatenate(chunks), ev)
    whole, size = event_chunks(path)
    assert size == tuple(SENSOR) and np.array_equal(np.concatenate(list(whole)), ev)
    a = list(fj.replay(path, packet_us="2ms", speed=None, sensor_size=SENSOR))
    b = list(fj.replay(ev, packet_us="2ms", speed=None))
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    with pytest.raises(ValueError, match="sensor"):
        list(event_chunks(path, sensor_size=(640, 480))[0])


class FakeCamera:
    """faery's camera stream contract: dimensions() and packets of faery's dtype."""

    DTYPE = np.dtype([("t", "=u8"), ("x", "=u2"), ("y", "=u2"), (("p", "on"), "?")])

    def __init__(self, events, cuts):
        self.events, self.cuts = events, cuts

    def dimensions(self):
        return SENSOR

    def __iter__(self):
        for a, b in zip([0, *self.cuts], [*self.cuts, len(self.events)], strict=True):
            out = np.empty(b - a, self.DTYPE)
            for f in ("t", "x", "y"):
                out[f] = self.events[f][a:b]
            out["on"] = self.events["p"][a:b] > 0
            yield out


def test_camera_adapter_yields_project_packets(db):
    ev = _stream(np.random.default_rng(13), 300, 10_000)
    cam = CameraSource(FakeCamera(ev, [0, 1, 100, 100, 250]))
    assert cam.sensor_size == SENSOR
    packets = list(cam)
    assert all(p.dtype == EVENT_DTYPE for p in packets)
    assert np.array_equal(np.concatenate(packets), ev)
    loc = Localizer(db, "1ms", frame_config=_config("1ms"), keep_frames=True, max_empty_run=None)
    ests = [e for p in packets for e in loc.push(p)] + loc.flush()
    _check_against_offline(db, ests, ev, "1ms")


# --------------------------------------------------------------------------- CLI


@pytest.fixture
def files(tmp_path, db):
    ev = _stream(np.random.default_rng(14), 800, 40_000, t0=5_000)
    db_path = db.save(tmp_path / "db.h5")
    ev_path = fj.save_events(tmp_path / "query.h5", ev, sensor_size=SENSOR)
    return db_path, ev_path, ev


def _localize(db_path, ev_path, out):
    from flash_jax.cli import main

    argv = ["localize", str(db_path), str(ev_path), "--window", "1ms", "--speed", "max"]
    return main([*argv, "--out", str(out)])


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_cli_localize_writes_the_offline_matches(files, tmp_path, db, capsys, monkeypatch):
    import sys

    db_path, ev_path, ev = files
    out = tmp_path / "est.csv"
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)  # the live status line
    rc = _localize(db_path, ev_path, out)
    assert rc == 0
    rows = _rows(out)
    packed, starts = _offline(db, ev, "1ms")
    busy = np.bitwise_count(packed).sum(axis=1) > 0
    idx, _ = reference_top1(packed[busy], db.packed, rac=True)
    assert [int(r["window"]) for r in rows] == list(range(len(packed)))
    assert [float(r["t_start_us"]) for r in rows] == starts.tolist()
    assert [int(r["match"]) for r in rows if r["empty"] == "0"] == idx.tolist()
    assert all(r["match"] == "-1" for r in rows if r["empty"] == "1")
    assert [float(r["position_0"]) for r in rows if r["empty"] == "0"] == db.positions[
        idx, 0
    ].tolist()
    captured = capsys.readouterr()
    text = captured.out
    assert f"{len(packed):,} windows" in text and "real-time factor" in text
    assert "\r" in captured.err and "windows/s" in captured.err and "ref " in captured.err
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_cli_localize_ctrl_c_keeps_what_was_computed(files, tmp_path, monkeypatch, capsys):
    db_path, ev_path, _ = files
    full = tmp_path / "full.csv"
    assert _localize(db_path, ev_path, full) == 0
    calls = {"n": 0}
    push = Localizer.push

    def interrupted(self, packet):
        calls["n"] += 1
        if calls["n"] == 10:
            raise KeyboardInterrupt
        return push(self, packet)

    monkeypatch.setattr(Localizer, "push", interrupted)
    part = tmp_path / "part.csv"
    rc = _localize(db_path, ev_path, part)
    assert rc == 130
    got, want = _rows(part), _rows(full)
    assert 0 < len(got) < len(want)
    drop = ("latency_ms",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in got] == [
        {k: v for k, v in r.items() if k not in drop} for r in want[: len(got)]
    ]
    assert "interrupted" in capsys.readouterr().out


def test_cli_localize_errors_are_one_line(files, tmp_path, capsys):
    from flash_jax.cli import main

    db_path, ev_path, _ = files
    assert (
        main(
            ["localize", str(db_path), str(tmp_path / "nope.h5"), "--out", str(tmp_path / "x.csv")]
        )
        == 1
    )
    assert "not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["localize", str(db_path), str(ev_path), "--speed", "fast"])


# --------------------------------------------------------------------------- the experiment


@pytest.mark.slow
def test_online_latency_script_reports_the_offline_windows(tmp_path):
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
    import online_latency

    cache, out = tmp_path / "sim", tmp_path / "out"
    rows = online_latency.main(
        [
            "--duration",
            "0.6",
            "--cache",
            str(cache),
            "--n-refs",
            "3000",
            "--windows",
            "1ms",
            "--stream-s",
            "0.02",
            "--start-s",
            "0.3",
            "--warm-s",
            "0.01",
            "--bandwidth-bytes",
            str(1 << 20),
            "--out",
            str(out),
        ]
    )
    from flash_jax.simulator import synthetic_pair

    _, qry = synthetic_pair(preset="indoor", duration_s=0.6, cache_dir=cache)
    t0 = int(qry.events["t"][0] + 0.3e6)
    packed, _ = fj.packed_frames(fj.events_between(qry.events, t0, t0 + 20_000), "1ms")
    active = np.bitwise_count(packed).sum(axis=1)
    assert [(r["database"], r["search"]) for r in rows] == [
        ("own", "per-query"),
        ("own", "batched"),
        ("qcr-scale", "per-query"),
        ("qcr-scale", "batched"),
    ]
    for r in rows:
        assert r["windows"] == len(packed) and r["searched"] == int((active > 0).sum())
        assert r["mean_active_pixels"] == pytest.approx(active[active > 0].mean())
        assert r["real_time_factor"] == pytest.approx(r["stream_s"] / r["busy_s"])
    assert rows[2]["n_refs"] == 3000
    saved = json.loads((out / "online_latency.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(rows))
    assert "| qcr-scale | 3,000 | 1 ms | batched |" in (out / "online_latency.md").read_text()


def test_warm_up_compiles_the_first_pushes_shapes(db):
    # after the build's warm-up the stream's first pushes compile nothing, and the
    # estimates are those of a localiser built without it
    from flash_jax.search import transposed_programs

    rng = np.random.default_rng(7)
    events = _stream(rng, 600, 20_000)
    cold = Localizer(db, layout="transposed", warm=False)
    warm = Localizer(db, layout="transposed")
    assert warm.warm_up() > 0  # one search per shape, again (all compiled now)
    before = transposed_programs._TRACE_COUNT["match"]
    got = _run(warm, events, [4000, 8000, 12000, 16000])
    assert transposed_programs._TRACE_COUNT["match"] == before
    want = _run(cold, events, [4000, 8000, 12000, 16000])
    assert [(e.window, e.index, e.score) for e in got] == [
        (e.window, e.index, e.score) for e in want
    ]
    assert warm.stats().searched == cold.stats().searched > 0
