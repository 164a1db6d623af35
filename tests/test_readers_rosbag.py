"""ROS1/ROS2 bags: event_camera_msgs/EventPacket (EVT3 by faery) and dvs_msgs edge cases.

Bags are written with rosbags' own Writer and serialisers; EVT3 payloads
with faery's encoder. The events handed to the encoders are the reference.
"""

from __future__ import annotations

import numpy as np
import pytest

from flash_jax.events import EVENT_DTYPE, make_events
from flash_jax.readers import load_events

pytest.importorskip("rosbags", reason="rosbags (flash-jax[rosbag]) is not installed")

SENSOR = (346, 260)


def random_events(n=300, seed=0, sensor=SENSOR, t0=1_600_000_000_000_000):
    rng = np.random.default_rng(seed)
    t = t0 + np.sort(rng.integers(0, 2_000_000, n))
    return make_events(
        t,
        rng.integers(0, sensor[0], n),
        rng.integers(0, sensor[1], n),
        rng.integers(0, 2, n),
        sensor_size=sensor,
    )


def dvs_message(store, evs, seq, width, height, ros2=False):
    Event = store.types["dvs_msgs/msg/Event"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    items = [
        Event(
            x=int(e["x"]),
            y=int(e["y"]),
            ts=Time(sec=int(e["t"] // 10**6), nanosec=int(e["t"] % 10**6) * 1000),
            polarity=bool(e["p"]),
        )
        for e in evs
    ]
    header = (
        Header(stamp=Time(sec=0, nanosec=0), frame_id="cam")
        if ros2
        else Header(seq=seq, stamp=Time(sec=0, nanosec=0), frame_id="cam")
    )
    return store.types["dvs_msgs/msg/EventArray"](
        header=header, height=height, width=width, events=items
    )


def write_ros1(path, msgtype, messages):
    from rosbags.rosbag1 import Writer

    from flash_jax.readers.rosbag import event_typestore

    store = event_typestore()
    with Writer(path) as writer:
        conn = writer.add_connection("/events", msgtype, typestore=store)
        for i, msg in enumerate(messages(store)):
            writer.write(conn, 10**9 * (i + 1), store.serialize_ros1(msg, msgtype))
    return path


def write_ros2(folder, msgtype, messages, storage):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from flash_jax.readers.rosbag import event_typestore

    store = event_typestore(ros2=True)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(folder, version=9, storage_plugin=plugin) as writer:
        conn = writer.add_connection("/events", msgtype, typestore=store)
        for i, msg in enumerate(messages(store)):
            writer.write(conn, 10**9 * (i + 1), store.serialize_cdr(msg, msgtype))
    return folder


def test_zero_size_messages_read_with_sensor_size(tmp_path):
    ev = random_events()
    path = write_ros1(
        tmp_path / "zero.bag",
        "dvs_msgs/msg/EventArray",
        lambda s: [dvs_message(s, ev[:100], 0, 0, 0), dvs_message(s, ev[100:], 1, 0, 0)],
    )
    with pytest.raises(ValueError, match=r"zero\.bag: every message .* 0x0 sensor"):
        load_events(path)
    out = load_events(path, sensor_size=SENSOR)
    np.testing.assert_array_equal(out.events, ev)


def test_empty_first_message_with_zero_size_is_ignored_for_the_size(tmp_path):
    ev = random_events()
    path = write_ros1(
        tmp_path / "first.bag",
        "dvs_msgs/msg/EventArray",
        lambda s: [dvs_message(s, ev[:0], 0, 0, 0), dvs_message(s, ev, 1, *SENSOR)],
    )
    out = load_events(path)
    assert out.sensor_size == SENSOR
    np.testing.assert_array_equal(out.events, ev)
    two = write_ros1(
        tmp_path / "two.bag",
        "dvs_msgs/msg/EventArray",
        lambda s: [dvs_message(s, ev[:5], 0, 240, 180), dvs_message(s, ev[5:], 1, *SENSOR)],
    )
    with pytest.raises(ValueError, match="different sensor sizes"):
        load_events(two)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_dvs_event_array(tmp_path, storage):
    ev = random_events(80)
    folder = write_ros2(
        tmp_path / "bag",
        "dvs_msgs/msg/EventArray",
        lambda s: [
            dvs_message(s, ev[:30], 0, *SENSOR, ros2=True),
            dvs_message(s, ev[30:], 1, *SENSOR, ros2=True),
        ],
        storage,
    )
    out = load_events(folder)
    assert out.metadata["ros2"] and out.metadata["messages"] == 2
    np.testing.assert_array_equal(out.events, ev)
    file = next(folder.glob("*.mcap" if storage == "mcap" else "*.db3"))
    np.testing.assert_array_equal(load_events(file).events, ev)


# --- EventPacket with EVT3 payload -------------------------------------------------------


def evt3_payload(tmp_path, ev, size):
    faery = pytest.importorskip("faery", reason="faery (flash-jax[prophesee]) is not installed")
    src = np.zeros(len(ev), faery.EVENTS_DTYPE)
    src["t"], src["x"], src["y"], src["on"] = ev["t"], ev["x"], ev["y"], ev["p"] == 1
    raw = tmp_path / "payload.raw"
    with faery.evt.Encoder(str(raw), "evt3", False, size, True) as enc:
        enc.write({"events": src})
    data = raw.read_bytes()
    pos = 0
    while data[pos : pos + 1] == b"%":  # strip faery's header: packets carry the bare stream
        pos = data.index(b"\n", pos) + 1
    return data[pos:]


def packets(store, payload, width, height, cuts, encoding="evt3", ros2=False):
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    Packet = store.types["event_camera_msgs/msg/EventPacket"]
    out = []
    bounds = [0, *cuts, len(payload)]
    for seq, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        header = (
            Header(stamp=Time(sec=1, nanosec=0), frame_id="cam")
            if ros2
            else Header(seq=seq, stamp=Time(sec=1, nanosec=0), frame_id="cam")
        )
        out.append(
            Packet(
                header=header,
                height=height,
                width=width,
                seq=seq,
                time_base=0,
                encoding=encoding,
                is_bigendian=False,
                events=np.frombuffer(payload[a:b], np.uint8).copy(),
            )
        )
    return out


def camera_events(n=20_000, seed=1, size=(640, 480)):
    # Camera-dense, across the 2**24 µs EVT3 time wrap.
    rng = np.random.default_rng(seed)
    t = 16_000_000 + np.sort(rng.integers(0, 2_000_000, n))
    return make_events(
        t,
        rng.integers(0, size[0], n),
        rng.integers(0, size[1], n),
        rng.integers(0, 2, n),
        sensor_size=size,
    )


def test_ros1_event_packet_evt3(tmp_path):
    ev = camera_events()
    payload = evt3_payload(tmp_path, ev, (640, 480))
    cuts = [2 * (len(payload) // 6), 2 * (len(payload) // 3), 2 * (len(payload) // 3) + 2]
    path = write_ros1(
        tmp_path / "ec.bag",
        "event_camera_msgs/msg/EventPacket",
        lambda s: packets(s, payload, 640, 480, cuts),
    )
    out = load_events(path)
    assert out.metadata["msgtype"] == "event_camera_msgs/msg/EventPacket"
    assert out.sensor_size == (640, 480) and out.events.dtype == EVENT_DTYPE
    np.testing.assert_array_equal(out.events, ev)
    # width = height = 0 packets: the caller's size.
    zero = write_ros1(
        tmp_path / "ec0.bag",
        "event_camera_msgs/msg/EventPacket",
        lambda s: packets(s, payload, 0, 0, cuts),
    )
    np.testing.assert_array_equal(load_events(zero, sensor_size=(640, 480)).events, ev)
    mono = write_ros1(
        tmp_path / "mono.bag",
        "event_camera_msgs/msg/EventPacket",
        lambda s: packets(s, payload, 640, 480, [], encoding="mono"),
    )
    with pytest.raises(ValueError, match="encoding 'mono'; only 'evt3'"):
        load_events(mono)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_event_packet_evt3(tmp_path, storage):
    ev = camera_events(8000, seed=2)
    payload = evt3_payload(tmp_path, ev, (640, 480))
    folder = write_ros2(
        tmp_path / "bag",
        "event_camera_msgs/msg/EventPacket",
        lambda s: packets(s, payload, 640, 480, [2 * (len(payload) // 4)], ros2=True),
        storage,
    )
    out = load_events(folder)
    assert out.metadata["ros2"] and out.metadata["messages"] == 2
    np.testing.assert_array_equal(out.events, ev)


def test_iter_events_on_a_bag_equals_load_events(tmp_path):
    from flash_jax.readers import iter_events

    ev = random_events(500)
    path = write_ros1(
        tmp_path / "it.bag",
        "dvs_msgs/msg/EventArray",
        lambda s: [dvs_message(s, ev[:200], 0, *SENSOR), dvs_message(s, ev[200:], 1, *SENSOR)],
    )
    parts = list(iter_events(path, chunk_events=123))
    assert [len(p) for p in parts] == [123, 123, 123, 123, 8]
    np.testing.assert_array_equal(np.concatenate(parts), load_events(path).events)


def test_event_packet_evt3_time_base_is_openebs_across_packets(tmp_path):
    """Camera markers (TIME_HIGH, TIME_LOW X, TIME_LOW Y < X, no event between) inside
    EventPacket payloads cut at arbitrary words: times as OpenEB decodes them (each
    TIME_LOW as sent), not faery's (late by up to X - Y µs after each marker)."""
    pytest.importorskip("faery", reason="faery (flash-jax[prophesee]) is not installed")
    from evt3_reference import encode

    ev = camera_events(30_000, seed=3)
    words = encode(ev["t"], ev["x"], ev["y"], ev["p"], markers=range(0, 4096, 5))
    payload = words.tobytes()
    cuts = [2 * 7, 2 * (len(words) // 3), 2 * (len(words) // 3 + 1), 2 * (len(words) - 5)]
    path = write_ros1(
        tmp_path / "markers.bag",
        "event_camera_msgs/msg/EventPacket",
        lambda s: packets(s, payload, 640, 480, cuts),
    )
    out = load_events(path)
    assert out.metadata["messages"] == len(cuts) + 1
    np.testing.assert_array_equal(out.events, ev)
    # faery alone on the same stream is late for events after a marker.
    import faery

    raw = tmp_path / "alone.raw"
    raw.write_bytes(b"% evt 3.0\n% format EVT3;width=640;height=480\n% end\n" + payload)
    with faery.evt.Decoder(str(raw), None, None) as dec:
        alone = np.concatenate([q["events"]["t"] for q in dec if "events" in q]).astype(np.int64)
    assert np.count_nonzero(alone != ev["t"]) > 100 and np.all(alone >= ev["t"])
