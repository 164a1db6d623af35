"""Prophesee EVT2/EVT3 .raw, DAT and Event Stream .es, against faery's own writers/readers.

Every file is written by faery's encoder into tmp_path; the events handed to
the encoder are the reference (and faery's decoder output is checked to
agree, so a failure tells which side moved).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from flash_jax.events import EVENT_DTYPE
from flash_jax.readers import iter_events, load_events

faery = pytest.importorskip(
    "faery", reason="faery (flash-jax[prophesee]) is not installed: Prophesee/ES readers untested"
)

PHASES = [Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink]
SIZE = (640, 480)


def camera_like(n=30_000, seed=0, size=SIZE, t_start=16_000_000, span=2_000_000):
    """A stream as dense as a camera's (gaps << 70 ms), crossing EVT3's 2**24 µs wrap."""
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, faery.EVENTS_DTYPE)
    ev["t"] = t_start + np.sort(rng.integers(0, span, n))
    ev["x"] = rng.integers(0, size[0], n)
    ev["y"] = rng.integers(0, size[1], n)
    ev["on"] = rng.integers(0, 2, n).astype(bool)
    return ev


def as_reference(ev):
    out = np.empty(len(ev), EVENT_DTYPE)
    out["t"], out["x"], out["y"] = ev["t"], ev["x"], ev["y"]
    names = ev.dtype.names
    out["p"] = ev["on"] if "on" in names else ev["p"] if "p" in names else ev["payload"]
    return out


def write_evt(path, ev, version, size=SIZE):
    with faery.evt.Encoder(str(path), version, False, size, True) as enc:
        enc.write({"events": ev})
    return path


def faery_decode_evt(path):
    with faery.evt.Decoder(str(path), None, None) as dec:
        return np.concatenate([p["events"] for p in dec if "events" in p])


@pytest.mark.parametrize("version", ["evt2", "evt3"])
def test_evt_raw_roundtrip_exact(tmp_path, version):
    ev = camera_like()
    assert ev["t"][0] < 2**24 < ev["t"][-1]  # the EVT3 time-high wrap is inside
    path = write_evt(tmp_path / f"rec_{version}.raw", ev, version)
    np.testing.assert_array_equal(faery_decode_evt(path), ev)  # the library agrees with itself
    out = load_events(path)
    assert out.metadata["format"] == "evt" and out.metadata["evt_version"] == version
    assert out.sensor_size == SIZE and out.metadata["declared_size"] == SIZE
    np.testing.assert_array_equal(out.events, as_reference(ev))


def test_evt_header_without_size_needs_sensor_size(tmp_path):
    ev = camera_like(2000)
    full = write_evt(tmp_path / "a.raw", ev, "evt2").read_bytes()
    body = full[full.index(b"% geometry") :].split(b"\n", 1)[1]
    gen3 = tmp_path / "gen3.raw"
    gen3.write_bytes(b"% Date 2020-01-01 00:00:00\n% evt 2.0\n% end\n" + body)
    with pytest.raises(ValueError, match=r"records no sensor size.*sensor_size="):
        load_events(gen3)
    out = load_events(gen3, sensor_size=SIZE)
    assert out.sensor_size == SIZE and out.metadata["declared_size"] is None
    np.testing.assert_array_equal(out.events, as_reference(ev))
    # A size too small for the events is caught, not clipped.
    with pytest.raises(ValueError, match="x=330 must be strictly smaller than width=320"):
        load_events(gen3, sensor_size=(320, 240))
    # The header's size wins over the caller's when they disagree: an error.
    with pytest.raises(ValueError, match="declares a 640x480 sensor"):
        load_events(tmp_path / "a.raw", sensor_size=(1280, 720))
    # No version line: evt_version= is required, and then used.
    nover = tmp_path / "nover.raw"
    nover.write_bytes(b"% geometry 640x480\n% end\n" + body)
    with pytest.raises(ValueError, match="evt_version"):
        load_events(nover, format="evt")
    again = load_events(nover, format="evt", evt_version="evt2")
    np.testing.assert_array_equal(again.events, as_reference(ev))


def test_evt_time_range_and_unsorted(tmp_path):
    ev = camera_like(20_000)
    path = write_evt(tmp_path / "r.raw", ev, "evt3")
    ref = as_reference(ev)
    t0, t1 = int(ref["t"][5000]) + 0.5, int(ref["t"][15000])
    got = load_events(path, t_range_us=(t0, t1)).events
    np.testing.assert_array_equal(got, ref[(ref["t"] >= t0) & (ref["t"] < t1)])


@pytest.mark.parametrize("event_type", ["cd", "2d"])
def test_dat_roundtrip_exact(tmp_path, event_type):
    src = camera_like(5000, size=(346, 260))
    ev = np.zeros(len(src), [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
    ev["t"], ev["x"], ev["y"], ev["payload"] = src["t"], src["x"], src["y"], src["on"]
    path = tmp_path / f"rec_{event_type}.dat"
    with faery.dat.Encoder(str(path), "dat2", event_type, False, (346, 260)) as enc:
        enc.write(ev)
    out = load_events(path)
    assert out.metadata["format"] == "dat" and out.metadata["event_type"] == event_type
    assert out.sensor_size == (346, 260)
    np.testing.assert_array_equal(out.events, as_reference(ev))
    # A real DAT header line names the format even with a misleading extension.
    renamed = tmp_path / "renamed.bin"
    data = path.read_bytes()
    renamed.write_bytes(b"% Data file containing CD events.\n" + data)
    np.testing.assert_array_equal(load_events(renamed).events, as_reference(ev))


def test_dat_payload_other_than_polarity_is_an_error(tmp_path):
    ev = np.zeros(3, [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
    ev["t"] = [1, 2, 3]
    ev["payload"] = [0, 5, 1]
    path = tmp_path / "bad.dat"
    with faery.dat.Encoder(str(path), "dat2", "cd", False, (346, 260)) as enc:
        enc.write(ev)
    with pytest.raises(ValueError, match="payload .*0/1, found 5"):
        load_events(path)


def es_flipped(ev, height):
    """Events as flash_jax reads them from an Event Stream file whose raw rows are
    ``ev["y"]``: the format counts y from the bottom row, flash_jax from the top."""
    out = as_reference(ev)
    out["y"] = height - 1 - ev["y"].astype(np.int64)
    return out


def test_es_dvs_and_atis(tmp_path):
    src = camera_like(4000, size=(346, 260))
    path = tmp_path / "rec.es"
    with faery.es.Encoder(str(path), "dvs", False, (346, 260)) as enc:
        enc.write(src)  # the low-level encoder writes y as given: rows from the bottom
    out = load_events(path)
    assert out.metadata["format"] == "es" and out.sensor_size == (346, 260)
    np.testing.assert_array_equal(out.events, es_flipped(src, 260))
    # faery's own file reader flips the rows the same way.
    high_level = faery.events_stream_from_file(path).to_array()
    np.testing.assert_array_equal(out.events, as_reference(high_level))
    atis = np.zeros(
        len(src),
        [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("exposure", "?"), ("polarity", "?")],
    )
    atis["t"], atis["x"], atis["y"], atis["polarity"] = src["t"], src["x"], src["y"], src["on"]
    atis["exposure"] = np.arange(len(src)) % 3 == 0
    apath = tmp_path / "atis.es"
    with faery.es.Encoder(str(apath), "atis", False, (346, 260)) as enc:
        enc.write(atis)
    keep = ~atis["exposure"]
    got = load_events(apath).events
    assert len(got) == int(keep.sum())
    np.testing.assert_array_equal(got["t"], atis["t"][keep])
    np.testing.assert_array_equal(got["x"], atis["x"][keep])
    np.testing.assert_array_equal(got["y"], 259 - atis["y"][keep].astype(np.int64))
    np.testing.assert_array_equal(got["p"], atis["polarity"][keep].astype(np.int8))
    np.testing.assert_array_equal(
        got, as_reference(faery.events_stream_from_file(apath).to_array())
    )
    generic = tmp_path / "generic.es"
    with faery.es.Encoder(str(generic), "generic", False, None):
        pass
    with pytest.raises(ValueError, match="'generic' has no DVS polarity events"):
        load_events(generic)


def es_dvs_bytes(size, events):
    """An Event Stream 2.0.0 DVS file written byte by byte from the format's definition
    (neuromorphic-systems ``sepia.hpp``): the signature ``Event Stream``, version bytes
    2 0 0, type byte 1 (DVS), width and height as uint16 LE; then per event, after
    ``0xFF`` bytes that each add 127 µs, one byte ``(dt << 1) | on`` (dt < 127) and x, y
    as uint16 LE, y counted from the **bottom** row."""
    out = bytearray(b"Event Stream" + bytes([2, 0, 0, 1]))
    out += np.array(size, "<u2").tobytes()
    t_prev = 0
    for t, x, y, on in events:
        dt = t - t_prev
        t_prev = t
        while dt >= 127:
            out.append(0xFF)
            dt -= 127
        out.append((dt << 1) | on)
        out += np.array([x, y], "<u2").tobytes()
    return bytes(out)


def test_es_rows_count_from_the_bottom_so_the_top_left_event_is_row_0(tmp_path):
    import flash_jax as fj

    width, height = 8, 6
    # ES coordinates (y from the bottom): top-left, bottom-right, then one more row up.
    raw = [(10, 0, height - 1, 1), (300, width - 1, 0, 0), (301, 3, 1, 1)]
    data = es_dvs_bytes((width, height), raw)
    path = tmp_path / "hand.es"
    path.write_bytes(data)
    # The bytes are what faery's encoder writes for the same raw events.
    ev = np.zeros(len(raw), faery.EVENTS_DTYPE)
    ev["t"], ev["x"], ev["y"], ev["on"] = zip(*raw, strict=True)
    with faery.es.Encoder(str(tmp_path / "faery.es"), "dvs", False, (width, height)) as enc:
        enc.write(ev)
    assert (tmp_path / "faery.es").read_bytes() == data
    out = load_events(path)
    assert out.sensor_size == (width, height)
    assert [tuple(int(v) for v in e) for e in out.events] == [
        (10, 0, 0, 1),  # the top-left pixel is row 0, column 0
        (300, width - 1, height - 1, 0),  # bottom-right: the last row
        (301, 3, height - 2, 1),
    ]
    np.testing.assert_array_equal(
        out.events, as_reference(faery.events_stream_from_file(path).to_array())
    )
    # Frames of the .es file equal those of the same scene in any other format (.npy here):
    # row 0 is the top row.
    same = tmp_path / "same.npy"
    np.save(same, out.events.copy())
    kw = dict(sensor_size=(width, height), frame_size=(width, height), t_start=0, t_end=400)
    es_frames, _ = fj.binary_frames(out.events, 400, **kw)
    npy_frames, _ = fj.binary_frames(
        load_events(same, sensor_size=(width, height)).events, 400, **kw
    )
    expected = np.zeros((1, height, width), bool)
    expected[0, 0, 0] = expected[0, height - 1, width - 1] = expected[0, height - 2, 3] = True
    np.testing.assert_array_equal(es_frames, expected)
    np.testing.assert_array_equal(npy_frames, expected)


def test_content_sniffing_names_formats(tmp_path):
    ev = camera_like(500)
    raw = write_evt(tmp_path / "x.raw", ev, "evt3")
    odd = tmp_path / "recording.bin"
    odd.write_bytes(raw.read_bytes())
    assert load_events(odd).metadata["format"] == "evt"
    for magic, name in ((b"#!AER-DAT2.0\r\n", "AEDAT 2.0"), (b"#!AER-DAT3.1\r\n", "AEDAT 3.1")):
        f = tmp_path / "old.aedat"
        f.write_bytes(magic + b"\x00" * 32)
        with pytest.raises(ValueError, match=rf"{name}.*does not read"):
            load_events(f)
    weird = tmp_path / "weird.txt"
    weird.write_bytes(b"% something else\n1 2 3 4\n")
    with pytest.raises(ValueError, match="names neither a Prophesee EVT"):
        load_events(weird)


@settings(max_examples=15, deadline=None, phases=PHASES)
@given(st.integers(1, 7000), st.sampled_from(["evt2", "evt3"]))
def test_iter_events_chunks_concatenate_to_load_events(tmp_path_factory, chunk, version):
    path = tmp_path_factory.mktemp("it") / "r.raw"
    if not path.exists():
        write_evt(path, camera_like(6000, seed=3), version)
    whole = load_events(path).events
    parts = list(iter_events(path, chunk_events=chunk))
    assert all(len(p) == chunk for p in parts[:-1]) and 0 < len(parts[-1]) <= chunk
    np.testing.assert_array_equal(np.concatenate(parts), whole)


def test_aedat4_written_by_faery_roundtrips_and_streams(tmp_path):
    pytest.importorskip("aedat", reason="aedat (flash-jax[aedat]) is not installed")
    ev = camera_like(5000, size=(346, 260), t_start=1_600_000_000_000_000)
    path = tmp_path / "rec.aedat4"
    faery.events_stream_from_array(ev, dimensions=(346, 260)).to_file(path)
    out = load_events(path)
    assert out.sensor_size == (346, 260)
    np.testing.assert_array_equal(out.events, as_reference(ev))
    parts = list(iter_events(path, chunk_events=777))
    np.testing.assert_array_equal(np.concatenate(parts), out.events)
    t0 = int(ev["t"][1000]) + 0.25
    part = load_events(path, t_range_us=(t0, None)).events
    np.testing.assert_array_equal(part, as_reference(ev)[ev["t"] > int(ev["t"][1000])])


def test_sniffing_by_format_line_and_event_stream_magic(tmp_path):
    ev = camera_like(1500)
    full = write_evt(tmp_path / "a.raw", ev, "evt3").read_bytes()
    body = full[full.index(b"% geometry") :].split(b"\n", 1)[1]
    only_format = tmp_path / "only_format.bin"  # no '% evt' line, no .raw extension
    only_format.write_bytes(b"% format EVT3;height=480;width=640\n% end\n" + body)
    out = load_events(only_format)
    assert out.metadata["format"] == "evt" and out.sensor_size == SIZE
    np.testing.assert_array_equal(out.events, as_reference(ev))
    es = tmp_path / "stream.bin"
    with faery.es.Encoder(str(es), "dvs", False, SIZE) as enc:
        enc.write(ev)
    assert load_events(es).metadata["format"] == "es"


def test_evt3_silence_across_a_wrap_decodes_exactly(tmp_path):
    """faery 0.7.1 alone loses the 2**24 µs loop after a silence of ~0.1 s; the reader's
    own time base (OpenEB's TIME_HIGH rule) counts it (the guard that refused such files
    is gone)."""
    base = np.arange(15_000_000, 19_000_000, 100, dtype=np.uint64)
    gapped = np.concatenate([base[base < 16_700_000], base[base >= 16_700_000] + 200_000])
    ev = np.zeros(len(gapped), faery.EVENTS_DTYPE)
    ev["t"] = gapped
    ev["x"] = np.arange(len(ev)) % 640
    ev["y"] = np.arange(len(ev)) % 480
    ev["on"] = np.arange(len(ev)) % 2 == 0
    path = write_evt(tmp_path / "gap.raw", ev, "evt3")
    assert faery_decode_evt(path)["t"][-1] < 2**24  # the library's own result is wrong
    np.testing.assert_array_equal(load_events(path).events, as_reference(ev))


# faery's contract that the reader relies on instead of re-checking every event
# (flash_jax.readers.prophesee docstring): coordinates beyond the decoding dimensions
# raise, and timestamps come back non-decreasing. Each is pinned on hand-made files.


def _shrink_header(data: bytes, fmt: str) -> bytes:
    if fmt == "es":
        i = data.index(np.array([640, 480], "<u2").tobytes())
        return data[:i] + np.array([100, 100], "<u2").tobytes() + data[i + 4 :]
    if fmt == "dat":
        return data.replace(b"% Width 640", b"% Width 100")
    data = data.replace(b"width=640", b"width=100").replace(b"height=480", b"height=100")
    return data.replace(b"% geometry 640x480", b"% geometry 100x100")


@pytest.mark.parametrize("fmt", ["evt2", "evt3", "dat", "es"])
def test_faery_contract_coordinates_beyond_the_header_size_raise(tmp_path, fmt):
    ev = camera_like(3000)
    path = tmp_path / f"big.{fmt}"
    if fmt in ("evt2", "evt3"):
        write_evt(path, ev, fmt)
    elif fmt == "dat":
        dat = np.zeros(len(ev), [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
        dat["t"], dat["x"], dat["y"], dat["payload"] = ev["t"], ev["x"], ev["y"], ev["on"]
        with faery.dat.Encoder(str(path), "dat2", "cd", False, SIZE) as enc:
            enc.write(dat)
    else:
        with faery.es.Encoder(str(path), "dvs", False, SIZE) as enc:
            enc.write(ev)
    small = tmp_path / f"small.{'raw' if fmt.startswith('evt') else fmt}"
    small.write_bytes(_shrink_header(path.read_bytes(), fmt))
    first_bad = int(np.flatnonzero((ev["x"] >= 100) | (ev["y"] >= 100))[0])
    assert first_bad < 50  # the events really are outside 100x100
    with pytest.raises(ValueError, match=r"(x|y) overflow .*must be strictly smaller than"):
        load_events(small)


def _unsorted_dat(tmp_path):
    """A DAT file whose 11th timestamp is below the 10th (faery's encoder refuses to write
    one, so the 8-byte records of a sorted file are edited: uint32 t, uint32 x|y|p)."""
    ev = np.zeros(50, [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
    ev["t"] = np.arange(50) * 100 + 1000
    ev["x"] = np.arange(50)
    path = tmp_path / "sorted.dat"
    with faery.dat.Encoder(str(path), "dat2", "cd", False, (346, 260)) as enc:
        enc.write(ev)
    data = path.read_bytes()
    start = data.index(b"% Height 260\n") + len(b"% Height 260\n") + 2  # + type, size bytes
    words = np.frombuffer(data[start:], "<u4").reshape(-1, 2).copy()
    assert words[:, 0].tolist() == ev["t"].tolist()
    words[10, 0] = words[9, 0] - 50
    bad = tmp_path / "unsorted.dat"
    bad.write_bytes(data[:start] + words.tobytes())
    return bad


def test_faery_contract_timestamps_come_back_non_decreasing(tmp_path):
    bad = _unsorted_dat(tmp_path)
    with faery.dat.Decoder(str(bad), None, None) as dec:
        alone = np.concatenate(list(dec))
    t = alone["t"].astype(np.int64)
    assert np.all(t[1:] >= t[:-1])  # clamped by faery: 1850 comes back as 1900
    assert t[10] == t[9] == 1900
    # The DAT reader checks the file's own timestamps, so the clamp is not returned.
    for sort in (False, True):
        with pytest.raises(ValueError, match=r"DAT timestamps are not sorted \(event 10 is"):
            load_events(bad, sort=sort)
    # The same for EVT 2.0 streams written without faery's monotonic check. EVT 3.0 times
    # come from the reader's own time base, which takes them as sent (tests/test_evt3_time.py):
    # the decrease is reported, and sort=True sorts the written times.
    ev = camera_like(2000, t_start=0)
    ev["t"][100] = ev["t"][99] - 500 if ev["t"][99] >= 500 else 0
    for version in ("evt2", "evt3"):
        path = tmp_path / f"u_{version}.raw"
        with faery.evt.Encoder(str(path), version, False, SIZE, False) as enc:
            enc.write({"events": ev})
        decoded = faery_decode_evt(path)
        t = decoded["t"].astype(np.int64)
        assert np.all(t[1:] >= t[:-1]), version
        if version == "evt2":
            np.testing.assert_array_equal(load_events(path).events, as_reference(decoded))
            continue
        assert t[100] == t[99]  # faery alone: clamped
        with pytest.raises(ValueError, match=r"not sorted: t\[100\] = .* < t\[99\]"):
            load_events(path)
        want = as_reference(ev)[np.argsort(ev["t"], kind="stable")]
        np.testing.assert_array_equal(load_events(path, sort=True).events, want)


def test_faery_chunks_are_taken_with_faerys_guarantees(monkeypatch, tmp_path):
    """faery decodes with the size the reader resolved, so its guarantees apply."""
    from flash_jax.readers import prophesee

    ev = camera_like(500)
    path = write_evt(tmp_path / "a.raw", ev, "evt2")
    seen = []
    real = prophesee.ChunkAssembler.add_records

    def spy(self, records, *, p="p", guaranteed=frozenset()):
        seen.append(frozenset(guaranteed))
        return real(self, records, p=p, guaranteed=guaranteed)

    monkeypatch.setattr(prophesee.ChunkAssembler, "add_records", spy)
    np.testing.assert_array_equal(load_events(path).events, as_reference(ev))
    assert seen and all(g == prophesee.FAERY_GUARANTEES for g in seen)


@pytest.mark.parametrize("fmt", ["evt2", "evt3", "dat", "es"])
@pytest.mark.parametrize("n", [0, 1, 3])
def test_tiny_files_equal_faery_alone(tmp_path, fmt, n):
    """Empty files and single events through the trusted path equal faery's own output."""
    ev = camera_like(max(n, 1), t_start=1000)[:n]  # EVT3: no silence across a wrap
    if fmt.startswith("evt"):
        path = write_evt(tmp_path / "a.raw", ev, fmt)
        alone = [q["events"] for q in faery.evt.Decoder(str(path), None, None) if "events" in q]
    elif fmt == "dat":
        dat = np.zeros(len(ev), [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
        dat["t"], dat["x"], dat["y"], dat["payload"] = ev["t"], ev["x"], ev["y"], ev["on"]
        path = tmp_path / "a.dat"
        with faery.dat.Encoder(str(path), "dat2", "cd", False, SIZE) as enc:
            if n:
                enc.write(dat)
        alone = list(faery.dat.Decoder(str(path), None, None))
    else:
        path = tmp_path / "a.es"
        with faery.es.Encoder(str(path), "dvs", False, SIZE) as enc:
            if n:
                enc.write(ev)
        alone = list(faery.events_stream_from_file(path))  # faery's reader: rows flipped
        ev = es_flipped(ev, SIZE[1])
    alone = [a for a in alone if len(a)]
    want = as_reference(np.concatenate(alone)) if alone else np.empty(0, EVENT_DTYPE)
    out = load_events(path)
    assert out.events.dtype == EVENT_DTYPE and len(out.events) == len(want) == n
    np.testing.assert_array_equal(out.events, want)
    np.testing.assert_array_equal(out.events, as_reference(ev))


def _dat_with_raw_times(path, times):
    """A DAT v2 file (346x260, cd) whose uint32 timestamps are ``times`` as written."""
    times = np.asarray(times, np.uint64)
    ev = np.zeros(len(times), [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
    ev["t"] = np.arange(len(times))
    ev["x"] = np.arange(len(times)) % 346
    ev["payload"] = np.arange(len(times)) % 2
    with faery.dat.Encoder(str(path), "dat2", "cd", False, (346, 260)) as enc:
        enc.write(ev)
    data = path.read_bytes()
    start = data.index(b"% Height 260\n") + len(b"% Height 260\n") + 2
    words = np.frombuffer(data[start:], "<u4").reshape(-1, 2).copy()
    assert words[:, 0].tolist() == list(range(len(times)))
    words[:, 0] = times
    path.write_bytes(data[:start] + words.tobytes())
    return ev


def test_dat_counter_rollover_is_decoded_and_small_drops_are_refused(tmp_path):
    """faery adds 2**32 after a drop of more than 2**31 µs (the 32-bit counter's
    rollover, after 71.6 min) and clamps smaller drops: the reader reads the first
    exactly and refuses the second."""
    top = 2**32 - 1000
    raw = [top - 10, top, 500, 900]  # rollover: 900 + 2**32 etc.
    ev = _dat_with_raw_times(tmp_path / "roll.dat", raw)
    out = load_events(tmp_path / "roll.dat").events
    assert out["t"].tolist() == [top - 10, top, 2**32 + 500, 2**32 + 900]
    assert out["x"].tolist() == ev["x"].tolist() and out["p"].tolist() == ev["payload"].tolist()
    for drop, refused in ((2**31 + 1, False), (2**31, True), (1, True)):
        path = tmp_path / f"drop_{drop}.dat"
        _dat_with_raw_times(path, [3_000_000_000, 3_000_000_000, (3_000_000_000 - drop) % 2**32])
        with faery.dat.Decoder(str(path), None, None) as dec:
            alone = np.concatenate(list(dec))["t"].tolist()
        if refused:
            assert alone == [3_000_000_000] * 3  # what faery alone returns: clamped
            with pytest.raises(ValueError, match=r"not sorted \(event 2 is earlier than event 1\)"):
                load_events(path)
        else:
            assert alone[2] == 3_000_000_000 - drop + 2**32
            assert load_events(path).events["t"].tolist() == alone


@pytest.mark.parametrize("block", [1, 2, 3, 7, 1 << 20])
def test_dat_first_decrease_matches_a_python_scan_across_blocks(tmp_path, block):
    from flash_jax.readers.prophesee import dat_first_decrease

    rng = np.random.default_rng(block)
    for trial in range(4):
        raw = np.sort(rng.integers(0, 2**31, 40)).astype(np.int64)
        if trial:
            i = int(rng.integers(1, 40))
            raw[i] = raw[i - 1] - int(rng.integers(1, 5))  # may be negative: wrap it
            raw[i:] = raw[i:] % 2**32
        path = tmp_path / f"d{trial}.dat"
        _dat_with_raw_times(path, raw % 2**32)
        u = (raw % 2**32).tolist()
        expected = next(
            (k for k in range(1, 40) if u[k] < u[k - 1] and u[k - 1] - u[k] <= 2**31), None
        )
        assert dat_first_decrease(path, block_events=block) == expected


@pytest.mark.parametrize(
    "lines",
    [
        ["% evt 2.1", "% format EVT21;height=720;width=1280"],  # what Metavision writes
        ["% format EVT2.1;height=720;width=1280"],  # the spelling faery accepts, then panics
        ["% evt 2.1", "% geometry 1280x720"],
    ],
)
def test_evt21_files_are_refused_by_name_before_faery_panics(tmp_path, capfd, lines):
    path = tmp_path / "imx636.raw"
    words = np.array([0x8000000000000010, 0x1000000100020003] * 4, "<u8")
    path.write_bytes(("\n".join(lines) + "\n% end\n").encode() + words.tobytes())
    with pytest.raises(ValueError, match="EVT 2.1 .raw file .* faery 0.7.1 .* does not decode"):
        load_events(path, sensor_size=(1280, 720))
    assert "panicked" not in capfd.readouterr().err  # refused before faery ran


class PanicException(BaseException):
    """Stands in for pyo3's PanicException (a BaseException, named so)."""


def test_a_rust_panic_in_faery_is_a_value_error_and_interrupts_pass(monkeypatch, tmp_path):
    from flash_jax.readers import prophesee

    path = write_evt(tmp_path / "a.raw", camera_like(50), "evt3")

    class Panics:
        def __init__(self, *args):
            raise PanicException("index out of bounds")

    monkeypatch.setattr(faery.evt, "Decoder", Panics)
    with pytest.raises(ValueError, match=r"faery failed .* \(a Rust panic: index out of bounds\)"):
        load_events(path)

    class PanicsLater:
        def __init__(self, *args):
            self.dimensions, self.version = SIZE, "evt3"

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def __next__(self):
            raise self.error

    PanicsLater.error = PanicException("attempt to subtract with overflow")
    monkeypatch.setattr(faery.evt, "Decoder", PanicsLater)
    with pytest.raises(ValueError, match=r"failed while decoding \(a Rust panic: attempt"):
        prophesee.read_prophesee(path, format="evt")
    PanicsLater.error = KeyboardInterrupt()
    with pytest.raises(KeyboardInterrupt):
        prophesee.read_prophesee(path, format="evt")
