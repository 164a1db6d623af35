"""AEDAT4 files (what DAVIS cameras record with DV), via the ``aedat`` package.

The file holds several streams (events, frames, IMU, triggers); the events of
one event stream are returned, its declared width/height become the sensor
size. Timestamps are the file's (Unix) microseconds.
"""

from __future__ import annotations

from ..events import check_int
from ._common import ChunkAssembler, EventFile, check_path, is_rust_panic, resolve_sensor_size

__all__ = ["iter_aedat4", "read_aedat4"]

MAGIC = b"#!AER-DAT4.0"


def _open_aedat4(path, sensor_size, stream_id):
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
    except BaseException as err:  # the extension raises RuntimeError/OSError, or panics
        if not isinstance(err, Exception) and not is_rust_panic(err):
            raise
        raise ValueError(f"{path}: cannot open AEDAT4 file, truncated or corrupt ({err})") from None
    event_streams = {k: v for k, v in streams.items() if v.get("type") == "events"}
    if stream_id is None:
        if len(event_streams) != 1:
            raise ValueError(
                f"{path}: expected one event stream, found {sorted(event_streams)} "
                f"(pass stream_id=); streams: {streams}"
            )
        stream_id = next(iter(event_streams))
    elif check_int("stream_id", stream_id) not in event_streams:
        raise ValueError(
            f"{path}: no event stream {stream_id}; event streams: {sorted(event_streams)}"
        )
    info = event_streams[stream_id]
    declared = (int(info["width"]), int(info["height"]))
    size = resolve_sensor_size(sensor_size, declared, fmt="AEDAT4", path=path)
    return path, decoder, streams, stream_id, size


def iter_aedat4(path, *, sensor_size=None, sort=False, t_range_us=None, stream_id=None):
    """Yield validated chunks, one per event packet of the stream (arguments as
    :func:`read_aedat4`). Memory: one packet at a time; order across packets is checked."""
    path, decoder, _, stream_id, size = _open_aedat4(path, sensor_size, stream_id)
    assembler = ChunkAssembler(sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    it = iter(decoder)
    while True:
        try:
            packet = next(it)
        except StopIteration:
            break
        except BaseException as err:  # RuntimeError/OSError, or a Rust panic
            if not isinstance(err, Exception) and not is_rust_panic(err):
                raise
            raise ValueError(f"{path}: AEDAT4 file is truncated or corrupt ({err})") from None
        if packet["stream_id"] != stream_id or "events" not in packet:
            continue
        chunk = assembler.add_records(packet["events"], p="on")
        if len(chunk):
            yield chunk
        if assembler.past_end:
            break


def read_aedat4(
    path, *, sensor_size=None, sort=False, t_range_us=None, stream_id=None
) -> EventFile:
    """Read the events of an AEDAT4 file.

    Packets are decoded by ``aedat`` and validated one by one
    (:func:`iter_aedat4`); decoding stops at the first packet past
    ``t_range_us[1]``.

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
    path, _, streams, stream_id, size = _open_aedat4(path, sensor_size, stream_id)
    chunks = list(
        iter_aedat4(path, sensor_size=size, sort=sort, t_range_us=t_range_us, stream_id=stream_id)
    )
    events = ChunkAssembler.concatenate(chunks, sort=sort, path=path)
    meta = {"format": "aedat4", "path": str(path), "stream_id": stream_id, "streams": streams}
    return EventFile(events, size, meta)
