"""Packet sources for the :class:`~flash_jax.online.Localizer`: file replay and live cameras.

A source is any iterable of event packets (:data:`flash_jax.EVENT_DTYPE`
arrays). :func:`replay` is a file or an array played back at recorded pace,
faster, or as fast as possible; it is (source of event chunks) -> (pacing):
:func:`event_chunks` reads the file, :func:`paced_packets` cuts and paces.
:class:`CameraSource` adapts a live camera stream (``faery``, optional extra
``flash-jax[camera]``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Iterator

import numpy as np

from ..checks import check_number
from ..events import EVENT_DTYPE, make_events, validate_events
from ..windows import as_window_us

__all__ = ["CameraSource", "event_chunks", "paced_packets", "replay"]


def event_chunks(
    path, *, sensor_size=None, format=None, chunk_events: int = 1_000_000
) -> tuple[Iterator[np.ndarray], tuple]:
    """The events of a file as an iterator of sorted chunks, and the sensor size.

    With ``sensor_size`` given, the file is streamed by
    :func:`flash_jax.iter_events` in chunks of ``chunk_events`` events: memory
    is one chunk (13 bytes per event, :data:`flash_jax.EVENT_DTYPE`) plus the
    reader's own buffer for the formats that stream (AEDAT4 packets, parquet
    row groups, HDF5/DSEC slices, Prophesee chunks, text blocks, ``.npy``);
    ``.npz`` and bags are read whole, then sliced. A file that declares a
    different sensor size raises when it is opened. Without ``sensor_size``
    the size must come from the file: it is read whole with
    :func:`flash_jax.load_events` (memory: the whole stream) and yielded as one
    chunk.

    Returns:
      ``(chunks, sensor_size)``.
    """
    from ..events import check_sensor_size
    from ..readers import iter_events, load_events

    if sensor_size is None:
        ef = load_events(path, format=format)
        return iter([ef.events]), ef.sensor_size
    sensor_size = check_sensor_size(sensor_size)
    chunks = iter_events(path, format=format, sensor_size=sensor_size, chunk_events=chunk_events)
    return chunks, sensor_size


def paced_packets(
    chunks: Iterable[np.ndarray],
    *,
    packet_us=1000,
    speed: float | None = 1.0,
    clock=time.perf_counter,
    sleep=time.sleep,
) -> Iterator[np.ndarray]:
    """Cut sorted event chunks into packets of ``packet_us`` of stream time, paced.

    Packet ``i`` holds the events of ``[t0 + i*packet_us, t0 + (i+1)*packet_us)``
    (``t0`` = the first event) and is due once ``(i+1)*packet_us / speed``
    of wall time has passed since the first packet. A consumer that falls
    behind gets every due packet at once, coalesced into one (the backlog the
    :class:`~flash_jax.online.Localizer` then searches as one batch). Packets
    with no event are not yielded (a silent stretch is a pause).

    Args:
      chunks: sorted event arrays, each later than the previous.
      packet_us: packet duration (µs, or a string such as ``"1ms"``).
      speed: 1.0 = recorded pace, 2.0 = twice as fast, None = no waiting.
      clock, sleep: the wall clock and sleep (seconds); for tests.

    Yields:
      Non-empty :data:`flash_jax.EVENT_DTYPE` arrays in time order.

    Raises:
      TypeError: ``speed`` not a number or None.
      ValueError: ``speed`` not positive and finite, a chunk out of order.
    """
    packet = as_window_us(packet_us)
    if speed is not None:
        speed = check_number("speed", speed, positive=True)
    carry = np.empty(0, EVENT_DTYPE)
    t0 = wall0 = None
    chunks = iter(chunks)
    more = True
    while more or carry.size:
        chunk = next(chunks, None) if more else None
        if chunk is None:
            more = False
        elif chunk.size:
            if carry.size and chunk["t"][0] < carry["t"][-1]:
                raise ValueError(
                    f"event chunks are out of order: t={int(chunk['t'][0])} us after "
                    f"t={int(carry['t'][-1])} us"
                )
            carry = np.concatenate([carry, chunk]) if carry.size else chunk
        while carry.size:
            if t0 is None:
                t0, wall0 = int(carry["t"][0]), clock()
            first = (int(carry["t"][0]) - t0) // packet + 1  # packet count at the first event
            if speed is None:
                n_due = first
            else:
                n_due = int((clock() - wall0) * speed * 1e6 // packet)
                if n_due < first:
                    sleep(max(0.0, float(first * packet / speed) / 1e6 - (clock() - wall0)))
                n_due = max(first, int((clock() - wall0) * speed * 1e6 // packet))
            end = math.ceil(t0 + n_due * packet)
            if more and carry["t"][-1] < end:
                break  # the packet may continue in the next chunk
            cut = int(np.searchsorted(carry["t"], end, side="left"))
            yield carry[:cut]
            carry = carry[cut:]


def replay(
    path_or_events,
    *,
    packet_us=1000,
    speed: float | None = 1.0,
    sensor_size=None,
    format=None,
    clock=time.perf_counter,
    sleep=time.sleep,
) -> Iterator[np.ndarray]:
    """Packets of a recording, played at recorded pace (``speed=1.0``), faster, or at once.

    Args:
      path_or_events: an event file (any format :func:`flash_jax.load_events`
        reads) or an event array (:data:`flash_jax.EVENT_DTYPE`).
      packet_us: packet duration in stream time (µs or ``"1ms"``).
      speed: pace multiplier; None = as fast as possible.
      sensor_size, format: as :func:`flash_jax.load_events` (files only).
      clock, sleep: for tests.

    Yields:
      Non-empty event packets in time order (see :func:`paced_packets`).
      Memory: see :func:`event_chunks` (streamed when ``sensor_size`` is given).
    """
    if getattr(getattr(path_or_events, "dtype", None), "names", None) is not None:
        # without a sensor size only the order and fields are checked here (the
        # Localizer checks coordinates against its own sensor)
        events = validate_events(path_or_events, sensor_size=sensor_size or (1 << 16, 1 << 16))
        chunks = iter([events])
    else:
        chunks, _ = event_chunks(path_or_events, sensor_size=sensor_size, format=format)
    return paced_packets(chunks, packet_us=packet_us, speed=speed, clock=clock, sleep=sleep)


class CameraSource:
    """A live event camera as a packet source (through ``faery``).

    ``faery.events_stream_from_camera`` opens the first camera found by its
    drivers (``neuromorphic-drivers`` or ``event-camera-drivers``; Inivation
    DAVIS346/DVXplorer, Prophesee EVK3/EVK4) and yields packets of dtype
    ``[("t", u8), ("x", u2), ("y", u2), ("on", bool)]``; each is converted to
    :data:`flash_jax.EVENT_DTYPE` (validated; timestamps in µs).

    Run with a camera::

        pip install "flash-jax[camera]"     # faery + neuromorphic-drivers
        # Linux: install the drivers' udev rules once (see neuromorphic-drivers' README)

        import flash_jax as fj
        db = fj.ReferenceDatabase.load("db.h5")
        cam = fj.online.CameraSource()
        loc = fj.Localizer(db, frame_config=fj.FrameConfig(
            sensor_size=cam.sensor_size, frame_size=db.config.frame_size,
            window_us=db.config.window_us))
        for packet in cam:
            for est in loc.push(packet):
                print(est.window, est.index, est.position)

    Args:
      stream: an object with ``dimensions() -> (width, height)`` that iterates
        over event packets (a ``faery`` events stream); None = open a camera
        with ``faery.events_stream_from_camera(driver=driver)``.
      driver: faery's ``driver`` (``"Auto"``, ``"NeuromorphicDrivers"``,
        ``"EventCameraDrivers"``).

    Raises:
      ImportError: faery is not installed (names the extra).
      ValueError: no camera found (faery's message).
    """

    def __init__(self, stream=None, *, driver: str = "Auto"):
        if stream is None:
            try:
                import faery
            except ImportError as err:
                raise ImportError(
                    "live cameras need faery: pip install 'flash-jax[camera]'"
                ) from err
            stream = faery.events_stream_from_camera(driver=driver)
        width, height = stream.dimensions()
        self.sensor_size = (int(width), int(height))
        self._stream = stream

    def __iter__(self) -> Iterator[np.ndarray]:
        for packet in self._stream:
            names = getattr(getattr(packet, "dtype", None), "names", None) or ()
            on = "p" if "p" in names else "on"
            yield make_events(
                packet["t"], packet["x"], packet["y"], packet[on], sensor_size=self.sensor_size
            )
