"""The EVT 3.0 time base (flash_jax.readers.evt3) against a word-by-word reference decoder
written from Prophesee's format documentation (tests/evt3_reference.py), and the readers
(.raw files) that use it with faery's x, y and polarity."""

from __future__ import annotations

import os

import numpy as np
import pytest
from evt3_reference import as_events, decode, encode, faery_times, raw_file
from hypothesis import given, settings
from hypothesis import strategies as st

from flash_jax.readers import iter_events, load_events
from flash_jax.readers.evt3 import FAERY_PACKET_WORDS, Evt3Clock, Evt3Packets

faery = pytest.importorskip(
    "faery", reason="faery (flash-jax[prophesee]) is not installed: EVT3 reader untested"
)

SIZE = (640, 480)


def th(v):
    return 0x8000 | v


def tl(v):
    return 0x6000 | v


def addr_y(v):
    return v


def addr_x(v, p=0):
    return 0x2000 | (p << 11) | v


def faery_alone(path):
    with faery.evt.Decoder(str(path), None, None) as dec:
        parts = [q["events"] for q in dec if "events" in q]
    return np.concatenate(parts) if parts else np.zeros(0, faery.EVENTS_DTYPE)


# Hand-made streams, with the times worked out by hand from the format's rules.
CASES = {
    # TIME_HIGH, TIME_LOW X, TIME_LOW Y < X, no event between: only Y counts.
    "marker": (
        [th(1), tl(0x100), addr_y(5), addr_x(1), th(2), tl(0x200), tl(0x100), addr_x(2)],
        [4096 + 0x100, 8192 + 0x100],
    ),
    "time low back with events": ([th(3), tl(50), addr_x(1), tl(20), addr_x(2)], [12338, 12308]),
    "same time high keeps time low": ([th(1), tl(7), th(1), addr_x(3)], [4096 + 7]),
    "new time high resets time low": ([th(1), tl(7), th(2), addr_x(3)], [8192]),
    "loop": ([th(4095), tl(5), addr_x(1), th(0), addr_x(2)], [4095 * 4096 + 5, 1 << 24]),
    "silence across a loop": (
        [th(4000), addr_x(1), th(100), addr_x(2)],
        [4000 * 4096, 2**24 + 100 * 4096],
    ),
    "step back 2047 is not a loop": ([th(2047), addr_x(1), th(0), addr_x(2)], [2047 * 4096, 0]),
    "step back 2048 is a loop": ([th(2048), addr_x(1), th(0), addr_x(2)], [2048 * 4096, 1 << 24]),
    "two loops": ([th(4095), th(0), th(4095), th(0), tl(1), addr_x(9)], [(2 << 24) + 1]),
    "events before the first time high are dropped": (
        [tl(9), addr_y(3), addr_x(1), 0x3000, 0x4003, th(1), addr_x(2)],
        [4096],
    ),
    "trigger and other words do not move time": (
        [th(1), tl(4), 0xA001, 0xE123, 0xF00F, 0x7003, addr_x(5)],
        [4096 + 4],
    ),
    "vector 12-12-8 at one time": (
        [th(1), tl(2), 0x3000 | 100, 0x4801, 0x4001, 0x5001],
        [4098] * 4,  # bits: 0x801 -> x 100, 111; 0x001 -> 112; 0x01 -> 124
    ),
}


@pytest.mark.parametrize("words, times", CASES.values(), ids=CASES.keys())
def test_hand_made_streams(tmp_path, words, times):
    dropped, ref = decode(words, SIZE[0])
    assert [e[0] for e in ref] == times  # the reference agrees with the hand-worked times
    path = raw_file(tmp_path / "h.raw", words, SIZE)
    got = load_events(path, sort=True).events
    order = np.argsort([e[0] for e in ref], kind="stable")
    np.testing.assert_array_equal(got, as_events(ref)[order])
    # faery's own x, y, polarity and count (it keeps the dropped events, at t = 0).
    alone = faery_alone(path)
    assert len(alone) == dropped + len(ref)
    np.testing.assert_array_equal(got["x"], alone["x"][dropped:][order])


def test_the_marker_makes_faery_alone_late(tmp_path):
    """The bug the time base fixes: faery 0.7.1 ignores a TIME_LOW below its predecessor."""
    words, times = CASES["marker"]
    path = raw_file(tmp_path / "m.raw", words, SIZE)
    assert faery_alone(path)["t"].tolist() == [4096 + 0x100, 8192 + 0x200]  # 256 µs late
    assert load_events(path).events["t"].tolist() == times == [4096 + 0x100, 8192 + 0x100]


def test_marker_stream_of_a_camera_decodes_exactly_where_faery_is_late(tmp_path):
    rng = np.random.default_rng(4)
    n = 40_000
    t = np.sort(rng.integers(16_500_000, 17_500_000, n))  # across the 2**24 µs loop
    x = rng.integers(0, SIZE[0], n)
    y = rng.integers(0, SIZE[1], n)
    p = rng.integers(0, 2, n)
    words = encode(t, x, y, p, markers=range(0, 4096, 7))
    path = raw_file(tmp_path / "cam.raw", words, SIZE)
    want = np.zeros(n, [("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])
    want["t"], want["x"], want["y"], want["p"] = t, x, y, p
    assert decode(words, SIZE[0]) == (0, [tuple(int(v) for v in e) for e in want])
    out = load_events(path)
    np.testing.assert_array_equal(out.events, want)
    alone = faery_alone(path)["t"].astype(np.int64)
    late = alone - t
    assert late.min() == 0 and np.count_nonzero(late) > 100  # faery alone: late events


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_camera_stream_with_steps_back_equals_the_reference(tmp_path, seed):
    """Many faery packets, with markers, TIME_LOW steps back followed by events, vectors,
    a loop, and (seed 2) a TIME_HIGH step back: the reader's times are the reference's
    wherever they come from (faery's kept or the computed ones)."""
    rng = np.random.default_rng(seed)
    n = 60_000
    t = np.sort(rng.integers(16_000_000, 17_600_000, n))
    t[rng.integers(0, n, n // 3)] = t[0]  # runs at one time, so some vectors
    t.sort()
    x, y, p = rng.integers(0, 600, n), rng.integers(0, 480, n), rng.integers(0, 2, n)
    words = list(encode(t, x, y, p, markers=range(0, 4096, 11), vectors=True))
    events_at = [i for i, w in enumerate(words) if w >> 12 == 0x2]
    for i in sorted(rng.choice(events_at, 40, replace=False), reverse=True):
        words[i + 1 : i + 1] = [tl(int(rng.integers(0, 4096))), addr_x(int(rng.integers(0, 640)))]
    if seed == 2:
        at = events_at[len(events_at) // 2]
        words[at + 1 : at + 1] = [th(5), tl(3), addr_x(7), th(4000)]  # back, then forward
    words = np.array(words, "<u2")
    dropped, ref = decode(words, SIZE[0])
    assert dropped == 0
    path = raw_file(tmp_path / "cam.raw", words, SIZE)
    got = load_events(path, sort=True).events
    order = np.argsort([e[0] for e in ref], kind="stable")
    np.testing.assert_array_equal(got, as_events(ref)[order])
    assert len(words) > 3 * FAERY_PACKET_WORDS


def test_vectors_at_every_column_and_across_the_right_edge(tmp_path):
    width = 64
    words = [th(1), addr_y(2)]
    for base in range(width):
        words += [tl(base), 0x3000 | (base % 2) << 11 | base, 0x4FFF, 0x4ABC, 0x50FF]
    path = raw_file(tmp_path / "v.raw", words, (width, 4))
    dropped, ref = decode(words, width)
    assert dropped == 0
    got = load_events(path).events
    np.testing.assert_array_equal(got, as_events(ref))
    # Masks 0xFFF, 0xABC (7 bits), 0xFF. At the edge they are cut to the columns left and x
    # stops at 63: base 40 yields 12 + 7 + 1 events, base 60 yields 4 + 0 + 1 (faery's rule).
    per_base = [len(got[got["t"] == 4096 + b]) for b in (0, 32, 40, 60, 63)]
    assert per_base == [12 + 7 + 8, 12 + 7 + 8, 12 + 7 + 1, 4 + 0 + 1, 1 + 0 + 1]


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.tuples(st.just(0x8), st.integers(0, 0xFFF)),  # TIME_HIGH
            st.tuples(st.just(0x6), st.integers(0, 0xFFF)),  # TIME_LOW
            st.tuples(st.sampled_from([0x2, 0x3]), st.integers(0, 63), st.integers(0, 1)),
            st.tuples(st.sampled_from([0x4, 0x5]), st.integers(0, 0xFFF)),
            st.tuples(st.just(0x0), st.integers(0, 15)),  # EVT_ADDR_Y
            st.tuples(st.sampled_from([0x1, 0x7, 0x9, 0xA, 0xE, 0xF]), st.integers(0, 0xFFF)),
        ),
        max_size=80,
    ),
    st.lists(st.integers(0, 80), max_size=4),
)
def test_clock_equals_the_reference_for_any_words_and_blocks(spec, cuts):
    words = np.array(
        [(k << 12) | (v[0] | (v[1] << 11) if len(v) == 2 else v[0]) for k, *v in spec], "<u2"
    )
    dropped, ref = decode(words, 64)
    clock = Evt3Clock(width=64)
    parts = [
        clock.feed(block) for block in np.split(words, sorted(min(c, len(words)) for c in cuts))
    ]
    assert sum(d for d, _ in parts) == dropped
    got = np.concatenate([t for _, t in parts])
    assert got.dtype == np.uint64 and got.tolist() == [e[0] for e in ref]


WORDS = st.lists(
    st.one_of(
        st.tuples(st.just(0x8), st.integers(0, 0xFFF)),
        st.tuples(st.just(0x8), st.integers(0, 40)),  # TIME_HIGH steps near each other
        st.tuples(st.just(0x6), st.integers(0, 0xFFF)),
        st.tuples(st.sampled_from([0x2, 0x3]), st.integers(0, 63), st.integers(0, 1)),
        st.tuples(st.sampled_from([0x4, 0x5]), st.integers(0, 0xFFF)),
        st.tuples(st.just(0x0), st.integers(0, 15)),
    ),
    max_size=60,
)


def as_words(spec):
    return np.array(
        [(k << 12) | (v[0] | (v[1] << 11) if len(v) == 2 else v[0]) for k, *v in spec], "<u2"
    )


@settings(max_examples=100, deadline=None)
@given(WORDS)
def test_the_faery_model_of_the_reference_is_faery(tmp_path_factory, spec):
    """tests/evt3_reference.faery_times (written from faery's source) equals faery 0.7.1."""
    words = as_words(spec)
    path = raw_file(tmp_path_factory.mktemp("fm") / "w.raw", words, (64, 16))
    assert faery_alone(path)["t"].tolist() == faery_times(words, 64)


@settings(max_examples=int(os.environ.get("EVT3_EXAMPLES", 200)), deadline=None)
@given(WORDS, st.integers(1, 9), st.sampled_from([False, True]), st.sampled_from([1, 2, 16]))
def test_packets_keep_faerys_times_only_where_they_are_openebs(
    tmp_path_factory, spec, packet_words, regular_start, batch
):
    """Per packet the time base either says faery's times are right or gives its own;
    composed with faery's (its model), the result is the reference's in every case."""
    words = as_words(spec)
    if regular_start:  # a stream that starts as cameras do, so the shortcut is tried
        words = np.concatenate([np.array([0x8001, 0x6000], "<u2"), words])
    at = []
    dropped, ref = decode(words, 64, word_index=at)
    faery_t = faery_times(words, 64)
    path = raw_file(tmp_path_factory.mktemp("pk") / "w.raw", words, (64, 16))
    offset = path.read_bytes().index(b"% end\n") + 6
    packets = Evt3Packets(path, offset=offset, width=64, packet_words=packet_words)
    packets.batch = batch  # packets checked at once
    got, got_dropped = [], 0
    for start in range(0, len(words), packet_words):
        mine = [i for i, w in enumerate(at) if start <= w < start + packet_words]
        result = packets.next_packet(len(mine))
        if result is None:
            got += [faery_t[i] for i in mine]
        else:
            got_dropped += result[0]
            got += result[1].tolist()
    assert packets.words_left() == 0
    assert (got_dropped, got) == (dropped, [e[0] for e in ref])
    with pytest.raises(ValueError, match="more packets"):
        packets.next_packet(0)


def test_a_regular_camera_stream_keeps_faerys_times_after_the_first_packet(tmp_path, monkeypatch):
    """The shortcut is taken where it applies: only the first packet (before which nothing
    is known) gets computed times on a stream without steps back; one with a marker-style
    step back gets them for the packets from the step back until the step is over."""
    from flash_jax.readers import evt3

    rng = np.random.default_rng(6)
    n = 40_000
    t = np.sort(rng.integers(0, 2_000_000, n))
    x, y, p = rng.integers(0, 640, n), rng.integers(0, 480, n), rng.integers(0, 2, n)
    computed = []
    real = evt3.Evt3Clock.feed

    def spy(self, words):
        computed.append(len(words))
        return real(self, words)

    monkeypatch.setattr(evt3.Evt3Clock, "feed", spy)
    plain = raw_file(tmp_path / "plain.raw", encode(t, x, y, p), SIZE)
    np.testing.assert_array_equal(load_events(plain).events["t"], t)
    assert computed == [FAERY_PACKET_WORDS]
    computed.clear()
    words = encode(t, x, y, p, markers=[400])
    assert words.tolist().index(th(400)) > FAERY_PACKET_WORDS  # not in the first packet
    marked = raw_file(tmp_path / "marked.raw", words, SIZE)
    np.testing.assert_array_equal(load_events(marked).events["t"], t)
    assert 2 <= len(computed) <= 3  # the first packet, the marker's (and the next)


def test_a_packet_with_another_event_count_is_refused(tmp_path):
    words = [th(1), tl(1), addr_x(1), tl(2), addr_x(2)]
    path = raw_file(tmp_path / "n.raw", words, SIZE)
    offset = path.read_bytes().index(b"% end\n") + 6
    first = Evt3Packets(path, offset=offset, width=640, packet_words=2)
    assert first.next_packet(0) is not None  # the first packet always gets computed times
    with pytest.raises(ValueError, match="yield 1 CD events, faery decoded 2"):
        first.next_packet(2)  # faery's times would be kept here: the count is still checked


def test_faery_packets_are_65536_bytes(tmp_path):
    """The packet cut the time base relies on (FAERY_PACKET_WORDS)."""
    words = [th(1)] + [tl(5)] * 40_000 + [addr_x(1)] + [tl(6)] * 40_000 + [addr_x(2)]
    path = raw_file(tmp_path / "p.raw", words, SIZE)
    with faery.evt.Decoder(str(path), None, None) as dec:
        sizes = [len(q.get("events", ())) for q in dec]
    assert FAERY_PACKET_WORDS == 32768 and sizes == [0, 1, 1]  # words 40001, 80002
    assert load_events(path).events["t"].tolist() == [4096 + 5, 4096 + 6]


def test_t0_header_line_is_added_as_faery_does(tmp_path):
    words = [th(1), tl(3), addr_x(4)]
    path = raw_file(tmp_path / "t0.raw", words, SIZE, extra_header=b"% t0 1000000\n")
    assert load_events(path).events["t"].tolist() == [1_000_000 + 4096 + 3]
    assert faery_alone(path)["t"].tolist() == [1_000_000 + 4096 + 3]


def test_data_that_faery_would_read_as_a_header_line_is_refused(tmp_path):
    """faery's header is every leading '%' line that is valid UTF-8, also after '% end':
    a first word 0x0A25 (bytes '%', newline) would be eaten. 0x8025 (bytes '%', 0x80: not
    UTF-8) is not, and reads normally."""
    ok = raw_file(tmp_path / "ok.raw", [th(0x025), tl(1), addr_x(2)], SIZE)
    assert load_events(ok).events["t"].tolist() == [0x025 * 4096 + 1]
    eaten = raw_file(tmp_path / "eaten.raw", [0x0A25, th(1), tl(1), addr_x(2)], SIZE)
    with pytest.raises(ValueError, match="starts with a '%' byte, which faery 0.7.1 reads as"):
        load_events(eaten)


def test_event_count_disagreement_is_an_error(tmp_path, monkeypatch):
    """The times are matched to faery's events by count: a mismatch is refused, not shifted."""
    from flash_jax.readers import evt3

    path = raw_file(tmp_path / "c.raw", [th(1), addr_x(1), addr_x(2)], SIZE)
    real = evt3.Evt3Clock.feed

    def one_less(self, words):
        dropped, t = real(self, words)
        return dropped, t[:-1]

    monkeypatch.setattr(evt3.Evt3Clock, "feed", one_less)
    with pytest.raises(ValueError, match="yield 1 CD events, faery decoded 2"):
        load_events(path)
    monkeypatch.undo()
    longer = raw_file(tmp_path / "l.raw", [th(1), addr_x(1)] + [tl(3)] * 40_000, SIZE)
    monkeypatch.setattr(evt3, "FAERY_PACKET_WORDS", 1 << 14)  # as if faery read 64 KiB
    with pytest.raises(ValueError, match="EVT3 words are left after faery's last packet"):
        load_events(longer)
    monkeypatch.setattr(evt3, "FAERY_PACKET_WORDS", 1 << 16)  # as if faery read 128 KiB
    with pytest.raises(ValueError, match="faery decoded more packets than the EVT3 words fill"):
        load_events(longer)


def test_iter_events_of_a_marker_stream_equals_load_events(tmp_path):
    rng = np.random.default_rng(5)
    n = 9000
    t = np.sort(rng.integers(0, 3_000_000, n))
    x, y, p = rng.integers(0, 640, n), rng.integers(0, 480, n), rng.integers(0, 2, n)
    path = raw_file(tmp_path / "m.raw", encode(t, x, y, p, markers=range(0, 4096, 3)), SIZE)
    whole = load_events(path).events
    np.testing.assert_array_equal(whole["t"], t)
    for chunk in (1, 777, 5000):
        np.testing.assert_array_equal(
            np.concatenate(list(iter_events(path, chunk_events=chunk))), whole
        )
