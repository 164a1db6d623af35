"""AEDAT4 files (what DAVIS cameras record with DV), via the ``aedat`` package.

The file holds several streams (events, frames, IMU, triggers); the events of
one event stream are returned, its declared width/height become the sensor
size. Timestamps are the file's (Unix) microseconds.
"""

from __future__ import annotations

import numpy as np

from ._common import EventFile, check_path, finish, resolve_sensor_size

__all__ = ["read_aedat4"]

MAGIC = b"#!AER-DAT4.0"


def read_aedat4(
    path, *, sensor_size=None, sort=False, t_range_us=None, stream_id=None
) -> EventFile:
    """Read the events of an AEDAT4 file.

    Args:
      path: the ``.aedat4`` file.
      sensor_size: optional ``(width, height)``; must equal the stream's.
      sort: sort unsorted timestamps instead of raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1``.
      stream_id: which event stream when the file has several (default: the
        only one).

    Returns:
      An :class:`EventFile`; ``metadata["stream_id"]`` names the stream.

    Raises:
      FileNotFoundError, ValueError (not AEDAT4, no/ambiguous event stream,
      truncated or corrupt, invalid events), ImportError (no ``aedat``).
    """
    try:
        import aedat
    except ImportError as err:  # pragma: no cover - aedat is in the test extra
        raise ImportError(
            "reading AEDAT4 needs the aedat package: pip install flash-jax[aedat]"
        ) from err
    path = check_path(path)
    with open(path, "rb") as fh:
        head = fh.read(len(MAGIC))
    if head != MAGIC:
        raise ValueError(f"{path} is not an AEDAT4 file (first bytes {head!r}, expected {MAGIC!r})")
    try:
        decoder = aedat.Decoder(str(path))
        streams = decoder.id_to_stream()
    except Exception as err:  # the extension raises plain RuntimeError/OSError
        raise ValueError(f"{path}: cannot open AEDAT4 file, truncated or corrupt ({err})") from None
    event_streams = {k: v for k, v in streams.items() if v.get("type") == "events"}
    if stream_id is None:
        if len(event_streams) != 1:
            raise ValueError(
                f"{path}: expected one event stream, found {sorted(event_streams)} "
                f"(pass stream_id=); streams: {streams}"
            )
        stream_id = next(iter(event_streams))
    elif stream_id not in event_streams:
        raise ValueError(
            f"{path}: no event stream {stream_id}; event streams: {sorted(event_streams)}"
        )
    info = event_streams[stream_id]
    declared = (int(info["width"]), int(info["height"]))
    size = resolve_sensor_size(sensor_size, declared, fmt="AEDAT4", path=path)
    chunks = []
    try:
        for packet in decoder:
            if packet["stream_id"] == stream_id and "events" in packet:
                chunks.append(packet["events"])
    except Exception as err:
        raise ValueError(f"{path}: AEDAT4 file is truncated or corrupt ({err})") from None
    if chunks:
        raw = np.concatenate(chunks)
        t = raw["t"]
        if t.size and t.max() > np.iinfo(np.int64).max:
            raise ValueError(f"{path}: timestamps overflow int64")
        t, x, y, p = t.astype(np.int64), raw["x"], raw["y"], raw["on"]
    else:
        t = x = y = np.empty(0, np.int64)
        p = np.empty(0, bool)
    events = finish(t, x, y, p, sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    meta = {"format": "aedat4", "path": str(path), "stream_id": stream_id, "streams": streams}
    return EventFile(events, size, meta)
