"""ROS1 bags with ``dvs_msgs/EventArray`` (the original Brisbane-Event-VPR release).

The bag container is read with the pure-Python ``rosbags`` package. The
message types are registered from their ``.msg`` definitions
(:data:`DVS_MSGS`), and the bag's connection must carry the same MD5 sum, so
a bag recorded with a different ``dvs_msgs`` layout is rejected rather than
misread. Payloads are then decoded with one vectorised numpy view per
message (the ROS1 wire layout of ``dvs_msgs/Event`` is a packed
``uint16 x, uint16 y, uint32 sec, uint32 nsec, uint8 polarity``, 13 bytes);
the tests check this against rosbags' own deserialiser.

Event timestamps come from each event's ``ts`` (not the bag record time):
``t_us = sec * 10**6 + round_half_up(nsec / 1000)``. The sensor size is the
``width``/``height`` the messages declare (all messages must agree).
"""

from __future__ import annotations

import numpy as np

from ._common import EventFile, check_path, finish, resolve_sensor_size

__all__ = ["DVS_MSGS", "dvs_typestore", "read_rosbag"]

#: ``.msg`` definitions of the rpg_dvs_ros message types, by ROS2-style name.
DVS_MSGS = {
    "dvs_msgs/msg/Event": "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
    "dvs_msgs/msg/EventArray": (
        "std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n"
    ),
}
EVENT_ARRAY = "dvs_msgs/msg/EventArray"

_WIRE_EVENT = np.dtype(
    [("x", "<u2"), ("y", "<u2"), ("sec", "<u4"), ("nsec", "<u4"), ("polarity", "u1")]
)
assert _WIRE_EVENT.itemsize == 13


def _import_rosbags():
    try:
        from rosbags.rosbag1 import Reader
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError as err:  # pragma: no cover - rosbags is in the test extra
        raise ImportError("reading ROS bags needs rosbags: pip install flash-jax[rosbag]") from err
    return Reader, Stores, get_types_from_msg, get_typestore


def dvs_typestore():
    """A rosbags ROS1 (Noetic) typestore with the dvs_msgs types registered."""
    _, Stores, get_types_from_msg, get_typestore = _import_rosbags()
    store = get_typestore(Stores.ROS1_NOETIC)
    types = {}
    for name, text in DVS_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _decode(raw: bytes, path, index: int):
    """One serialized EventArray -> (height, width, structured wire events)."""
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


def read_rosbag(
    path, *, sensor_size=None, sort=False, t_range_us=None, topic: str = "/dvs/events"
) -> EventFile:
    """Read the events of a ROS1 bag.

    Args:
      path: the ``.bag`` file.
      sensor_size: optional ``(width, height)``; must equal the declared one.
      sort: sort unsorted timestamps (e.g. overlapping messages) instead of
        raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1`` (applied
        after decoding; the bag index is ordered by record time, not event time).
      topic: the EventArray topic.

    Returns:
      An :class:`EventFile`; ``metadata`` has ``topic``, ``messages`` and
      ``md5sum``.

    Raises:
      FileNotFoundError, ValueError (not a bag, truncated, topic missing,
      different message type or definition, inconsistent sizes, unsorted,
      outside the sensor), ImportError (no rosbags).
    """
    Reader, *_ = _import_rosbags()
    path = check_path(path)
    with open(path, "rb") as fh:
        head = fh.read(13)
    if head != b"#ROSBAG V2.0\n":
        raise ValueError(f"{path} is not a ROS1 bag (first bytes {head!r})")
    store = dvs_typestore()
    expected_md5 = store.generate_msgdef(EVENT_ARRAY)[1]
    parts = []
    sizes = set()
    try:
        with Reader(path) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:
                topics = sorted({c.topic for c in reader.connections})
                raise ValueError(f"{path}: no topic {topic!r}; the bag has {topics}")
            for c in conns:
                if c.msgtype != EVENT_ARRAY or c.digest != expected_md5:
                    raise ValueError(
                        f"{path}: topic {topic!r} carries {c.msgtype} (md5 {c.digest}); "
                        f"expected {EVENT_ARRAY} with md5 {expected_md5}"
                    )
            for i, (_, _, raw) in enumerate(reader.messages(connections=conns)):
                height, width, wire = _decode(raw, path, i)
                sizes.add((width, height))
                parts.append(wire)
    except ValueError:
        raise
    except Exception as err:  # rosbags raises ReaderError and struct errors
        raise ValueError(f"{path}: ROS bag is truncated or corrupt ({err})") from None
    if len(sizes) > 1:
        raise ValueError(f"{path}: messages declare different sensor sizes {sorted(sizes)}")
    declared = next(iter(sizes)) if sizes else None
    size = resolve_sensor_size(sensor_size, declared, fmt="ROS bag", path=path)
    wire = np.concatenate(parts) if parts else np.empty(0, _WIRE_EVENT)
    t = wire["sec"].astype(np.int64) * 1_000_000 + (wire["nsec"].astype(np.int64) + 500) // 1000
    polarity = wire["polarity"]
    if polarity.size and polarity.max() > 1:
        raise ValueError(f"{path}: polarity bytes must be 0/1, found {int(polarity.max())}")
    events = finish(
        t,
        wire["x"],
        wire["y"],
        polarity,
        sensor_size=size,
        sort=sort,
        t_range_us=t_range_us,
        path=path,
    )
    meta = {
        "format": "rosbag",
        "path": str(path),
        "topic": topic,
        "messages": len(parts),
        "md5sum": expected_md5,
    }
    return EventFile(events, size, meta)
