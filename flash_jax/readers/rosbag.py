"""ROS1 and ROS2 bags with ``dvs_msgs/EventArray`` or ``event_camera_msgs/EventPacket``.

The containers (ROS1 ``.bag``; ROS2 ``.db3`` / ``.mcap`` bags, given as the
bag folder or one of its files) are read with the pure-Python ``rosbags``
package. Two message types are understood:

* ``dvs_msgs/EventArray`` (rpg_dvs_ros; the original Brisbane-Event-VPR
  release). In ROS1 bags the connection must carry the MD5 sum of
  :data:`EVENT_MSGS`' definition, so a different layout is rejected rather
  than misread, and payloads are decoded with one numpy view per message
  (the ROS1 wire layout of ``dvs_msgs/Event`` is a packed ``uint16 x,
  uint16 y, uint32 sec, uint32 nsec, uint8 polarity``, 13 bytes; the tests
  check it against rosbags' deserialiser). ROS2 messages go through
  rosbags' CDR deserialiser. Timestamps come from each event's ``ts``:
  ``t_us = sec * 10**6 + round_half_up(nsec / 1000)``.
* ``event_camera_msgs/EventPacket`` (the ROS / ROS2 ``metavision_driver``'s
  message) with ``encoding = "evt3"``: the ``events`` payloads are the
  camera's raw EVT 3.0 stream cut into packets. They are concatenated in
  bag order (the decoder state carries across packets) and decoded as an
  EVT 3.0 ``.raw`` file (:mod:`.prophesee`: x, y, polarity by faery, times
  as Prophesee's OpenEB decodes them, :mod:`.evt3`), so timestamps are the
  sensor's µs clock (``time_base`` is undefined for evt3). Other encodings
  are refused by name.

Sensor size: the ``width``/``height`` the messages declare; messages that
declare 0x0 (some recorders do, and an empty first message often does) are
ignored for the size, and when no message declares one, ``sensor_size=`` is
required. Messages declaring two different non-zero sizes are an error.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ._common import ChunkAssembler, EventFile, check_path, finish, resolve_sensor_size

__all__ = ["EVENT_MSGS", "DVS_MSGS", "dvs_typestore", "event_typestore", "read_rosbag"]

EVENT_ARRAY = "dvs_msgs/msg/EventArray"
EVENT_PACKET = "event_camera_msgs/msg/EventPacket"
#: ``.msg`` definitions of the rpg_dvs_ros message types, by ROS2-style name.
DVS_MSGS = {
    "dvs_msgs/msg/Event": "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
    EVENT_ARRAY: ("std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n"),
}
#: All message definitions this reader registers (dvs_msgs and event_camera_msgs).
EVENT_MSGS = {
    **DVS_MSGS,
    EVENT_PACKET: (
        "std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
        "string encoding\nbool is_bigendian\nuint8[] events\n"
    ),
}

_WIRE_EVENT = np.dtype(
    [("x", "<u2"), ("y", "<u2"), ("sec", "<u4"), ("nsec", "<u4"), ("polarity", "u1")]
)
assert _WIRE_EVENT.itemsize == 13


def _import_rosbags():
    try:
        import rosbags.rosbag1  # noqa: F401
        import rosbags.rosbag2  # noqa: F401
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError as err:  # pragma: no cover - rosbags is in the test extra
        raise ImportError("reading ROS bags needs rosbags: pip install flash-jax[rosbag]") from err
    return Stores, get_types_from_msg, get_typestore


def event_typestore(*, ros2: bool = False):
    """A rosbags typestore (ROS1 Noetic or ROS2 Humble) with the event message types."""
    Stores, get_types_from_msg, get_typestore = _import_rosbags()
    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    types = {}
    for name, text in EVENT_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def dvs_typestore():
    """A rosbags ROS1 (Noetic) typestore with the dvs_msgs (and event_camera_msgs) types."""
    return event_typestore(ros2=False)


def _decode_ros1_array(raw: bytes, path, index: int):
    """One serialized ROS1 EventArray -> (height, width, structured wire events)."""
    buf = memoryview(raw)
    try:
        # header: uint32 seq, uint32 sec, uint32 nsec, string frame_id
        (frame_len,) = np.frombuffer(buf, "<u4", 1, 12)
        pos = 16 + int(frame_len)
        height, width, count = (int(v) for v in np.frombuffer(buf, "<u4", 3, pos))
        pos += 12
        need = pos + count * _WIRE_EVENT.itemsize
        if need != len(buf):
            raise ValueError(f"payload has {len(buf)} bytes, the header implies {need}")
        events = np.frombuffer(buf, _WIRE_EVENT, count, pos)
    except ValueError as err:
        raise ValueError(
            f"{path}: EventArray message {index} is truncated or corrupt ({err})"
        ) from None
    return height, width, events


def _ros2_array_to_wire(msg):
    n = len(msg.events)
    wire = np.empty(n, _WIRE_EVENT)
    wire["x"] = [e.x for e in msg.events]
    wire["y"] = [e.y for e in msg.events]
    wire["sec"] = [e.ts.sec for e in msg.events]
    wire["nsec"] = [e.ts.nanosec for e in msg.events]
    wire["polarity"] = [e.polarity for e in msg.events]
    return wire


def _bag_location(path):
    """(what rosbags opens, ros2?) for a ROS1 file, a ROS2 folder or a file inside one."""
    path = Path(os.fspath(path))
    if path.is_dir():
        if not (path / "metadata.yaml").exists():
            raise ValueError(f"{path} is a folder without metadata.yaml: not a ROS2 bag")
        return path, True
    path = check_path(path)
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head.startswith(b"#ROSBAG V2.0"):
        return path, False
    if head.startswith(b"SQLite format 3\x00") or head.startswith(b"\x89MCAP"):
        if (path.parent / "metadata.yaml").exists():
            return path.parent, True
        return path, True
    raise ValueError(f"{path} is not a ROS1 or ROS2 bag (first bytes {head!r})")


def _open_reader(location, ros2):
    if ros2:
        from rosbags.rosbag2 import Reader
    else:
        from rosbags.rosbag1 import Reader
    return Reader(location)


def _pick_connections(reader, topic, path, store, ros2):
    supported = (EVENT_ARRAY, EVENT_PACKET)
    if topic is None:
        conns = [c for c in reader.connections if c.msgtype in supported]
        topics = sorted({c.topic for c in conns})
        if len(topics) != 1:
            have = sorted({(c.topic, c.msgtype) for c in reader.connections})
            raise ValueError(
                f"{path}: expected one topic of type {supported}, found {topics or 'none'} "
                f"(pass topic=); the bag has {have}"
            )
        topic = topics[0]
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        topics = sorted({c.topic for c in reader.connections})
        raise ValueError(f"{path}: no topic {topic!r}; the bag has {topics}")
    msgtypes = {c.msgtype for c in conns}
    if len(msgtypes) != 1 or next(iter(msgtypes)) not in supported:
        raise ValueError(
            f"{path}: topic {topic!r} carries {sorted(msgtypes)}; expected {EVENT_ARRAY} "
            f"or {EVENT_PACKET}"
        )
    msgtype = next(iter(msgtypes))
    if not ros2:
        expected_md5 = store.generate_msgdef(msgtype)[1]
        for c in conns:
            if c.digest != expected_md5:
                raise ValueError(
                    f"{path}: topic {topic!r} carries {c.msgtype} with md5 {c.digest}; "
                    f"expected md5 {expected_md5} (a different message definition)"
                )
    return topic, msgtype, conns


def read_rosbag(
    path, *, sensor_size=None, sort=False, t_range_us=None, topic: str | None = None
) -> EventFile:
    """Read the events of a ROS1 or ROS2 bag.

    Args:
      path: the ROS1 ``.bag`` file, or a ROS2 bag folder or its ``.db3`` /
        ``.mcap`` file.
      sensor_size: ``(width, height)``; must equal a declared size, required
        when every message declares 0x0.
      sort: sort unsorted timestamps (e.g. overlapping messages) instead of
        raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1`` (applied
        after decoding; the bag index is ordered by record time, not event time).
      topic: the event topic; None = the only topic carrying one of the two
        supported message types.

    Returns:
      An :class:`EventFile`; ``metadata`` has ``topic``, ``msgtype``,
      ``messages``, ``ros2`` and (ROS1) ``md5sum``.

    Raises:
      FileNotFoundError, ValueError (not a bag, truncated, topic missing or
      ambiguous, different message type or definition, unsupported packet
      encoding, inconsistent sizes, unsorted, outside the sensor),
      ImportError (no rosbags, or no faery for EventPacket).
    """
    _import_rosbags()
    if topic is not None and not isinstance(topic, str):
        raise TypeError(f"topic must be a string such as '/dvs/events', got {topic!r}")
    location, ros2 = _bag_location(path)
    path = Path(os.fspath(path))
    store = event_typestore(ros2=ros2)
    with tempfile.TemporaryDirectory(prefix="flash_jax_evt3_") as tmp:
        payload_path = os.path.join(tmp, "payload.raw")
        with open(payload_path, "wb") as payload_file:
            topic, msgtype, messages, sizes, parts = _scan(
                location, ros2, path, store, topic, payload_file
            )
        if len(sizes) > 1:
            raise ValueError(f"{path}: messages declare different sensor sizes {sorted(sizes)}")
        declared = next(iter(sizes)) if sizes else None
        if declared is None and sensor_size is None:
            raise ValueError(
                f"{path}: every message on {topic!r} declares a 0x0 sensor (or there are "
                "none); pass sensor_size=(width, height)"
            )
        size = resolve_sensor_size(sensor_size, declared, fmt="ROS bag", path=path)
        if msgtype == EVENT_PACKET:
            events = _decode_evt3(payload_path, size, sort, t_range_us, path)
        else:
            events = _wire_to_events(parts, size, sort, t_range_us, path)
    meta = {
        "format": "rosbag",
        "path": str(path),
        "topic": topic,
        "msgtype": msgtype,
        "messages": messages,
        "ros2": ros2,
    }
    if not ros2:
        meta["md5sum"] = store.generate_msgdef(msgtype)[1]
    return EventFile(events, size, meta)


def _scan(location, ros2, path, store, topic, payload_file):
    """Read the bag: (topic, msgtype, messages, declared sizes, dvs wire parts)."""
    sizes = set()
    parts = []
    messages = 0
    try:
        with _open_reader(location, ros2) as reader:
            topic, msgtype, conns = _pick_connections(reader, topic, path, store, ros2)
            for i, (_, _, raw) in enumerate(reader.messages(connections=conns)):
                messages += 1
                if msgtype == EVENT_ARRAY and not ros2:
                    height, width, wire = _decode_ros1_array(raw, path, i)
                else:
                    try:
                        msg = (
                            store.deserialize_cdr(raw, msgtype)
                            if ros2
                            else store.deserialize_ros1(raw, msgtype)
                        )
                    except Exception as err:
                        raise ValueError(
                            f"{path}: message {i} on {topic!r} is truncated or corrupt ({err})"
                        ) from None
                    height, width = int(msg.height), int(msg.width)
                    if msgtype == EVENT_ARRAY:
                        wire = _ros2_array_to_wire(msg)
                    else:
                        if msg.encoding != "evt3":
                            raise ValueError(
                                f"{path}: EventPacket message {i} has encoding "
                                f"{msg.encoding!r}; only 'evt3' packets are read"
                            )
                        if msg.is_bigendian:
                            raise ValueError(f"{path}: big-endian EVT3 packets are not supported")
                        payload_file.write(np.asarray(msg.events, dtype=np.uint8).tobytes())
                        wire = None
                if width and height:
                    sizes.add((width, height))
                if wire is not None and len(wire):
                    parts.append(wire)
    except (ValueError, ImportError):
        raise
    except Exception as err:  # rosbags raises ReaderError and struct errors
        raise ValueError(f"{path}: ROS bag is truncated or corrupt ({err})") from None
    return topic, msgtype, messages, sizes, parts


def _wire_to_events(parts, size, sort, t_range_us, path):
    wire = np.concatenate(parts) if parts else np.empty(0, _WIRE_EVENT)
    t = wire["sec"].astype(np.int64) * 1_000_000 + (wire["nsec"].astype(np.int64) + 500) // 1000
    polarity = wire["polarity"]
    if polarity.size and polarity.max() > 1:
        raise ValueError(f"{path}: polarity bytes must be 0/1, found {int(polarity.max())}")
    return finish(
        t,
        wire["x"],
        wire["y"],
        polarity,
        sensor_size=size,
        sort=sort,
        t_range_us=t_range_us,
        path=path,
    )


def _decode_evt3(payload_path, size, sort, t_range_us, path):
    """Decode the concatenated EVT3 payloads with faery (header written here)."""
    from .prophesee import iter_prophesee

    body = Path(payload_path)
    if body.stat().st_size == 0:
        return ChunkAssembler.concatenate([], sort=sort, path=path)
    with_header = body.with_name("stream.raw")
    with open(with_header, "wb") as out, open(body, "rb") as src:
        out.write(f"% evt 3.0\n% format EVT3;width={size[0]};height={size[1]}\n% end\n".encode())
        while block := src.read(1 << 24):
            out.write(block)
    body.unlink()
    try:
        chunks = list(
            iter_prophesee(
                with_header, format="evt", sensor_size=size, sort=sort, t_range_us=t_range_us
            )
        )
    except ValueError as err:
        raise ValueError(f"{path}: EVT3 payload: {err}") from None
    return ChunkAssembler.concatenate(chunks, sort=sort, path=path)
