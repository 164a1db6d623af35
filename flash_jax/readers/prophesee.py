"""Prophesee EVT2/EVT3 ``.raw`` and ``.dat`` files, and Event Stream ``.es``, via ``faery``.

The bytes are decoded by `faery <https://github.com/aestream/faery>`_ 0.7.1
(Rust, LGPL-3.0; install ``flash-jax[prophesee]``); why faery and not
``expelliarmus``, and what was measured, is in
``experiments/results/reader_speed/notes.md``.

Formats, where the sensor size comes from, and the timestamps:

* **EVT 2.0 / 3.0 ``.raw``** (Metavision/OpenEB cameras: Gen3, Gen4,
  IMX636): the ``% format EVT3;width=..;height=..`` or ``% geometry WxH``
  header line. Gen3 headers carry neither; then ``sensor_size=`` is
  required (never a default: faery's own fallback is 1280x720). The EVT
  version comes from the ``% evt`` / ``% format`` line, else
  ``evt_version=`` (``"evt2"`` or ``"evt3"``). Trigger words are skipped.
  EVT 2.1 (64-bit words, which IMX636 and GenX320 cameras can record) is
  refused by its header line with a ``ValueError``: faery 0.7.1 does not
  decode it (it panics). A panic inside faery on any file also becomes a
  ``ValueError``. Timestamps are the camera's µs since its start (plus a
  ``% t0`` header line's value, as faery adds it). **EVT 3.0** times follow
  Prophesee's OpenEB decoder, not faery's: each TIME_LOW word taken as sent,
  TIME_HIGH loops of the 24-bit counter counted by OpenEB's rule, events
  before the first TIME_HIGH dropped (:mod:`flash_jax.readers.evt3`, which
  also says which of faery's times are kept). Such times can step back:
  unsorted streams raise unless ``sort=True``. x, y, polarity and the
  number of events are faery's; the event count of every faery packet is
  checked against the words (a mismatch is a ``ValueError``).
* **DAT** (``% Data file containing CD events``, versions 1 and 2, event
  types ``cd`` and ``2d``): the ``% Width`` / ``% Height`` header lines,
  else ``sensor_size=``. The 4-bit payload is the polarity (must be 0/1).
* **Event Stream ``.es``** (``Event Stream`` magic, v2): the header's
  width and height. The format counts y from the **bottom** row
  (``sepia.hpp``: "y is 0 on the bottom"); the reader returns
  ``height - 1 - y``, so row 0 is the top row as in every other format (as
  faery's own ``events_stream_from_file`` does). DVS streams are read as
  they are otherwise; ATIS streams keep their change-detection events
  (exposure-measurement events are dropped); generic and colour streams are
  refused.

What faery 0.7.1 guarantees, and what is therefore not re-checked per event
(tests in ``tests/test_readers_prophesee.py`` pin each point on hand-made
files, so a faery release that changes it fails CI): its EVT2/EVT3/DAT/ES
decoders raise on any ``x >= width`` or ``y >= height`` of the dimensions
they decode with (the header's, else ``sensor_size=``), and they return
non-decreasing timestamps (a timestamp below its predecessor comes back
clamped to it). For DAT, whose records hold plain uint32 timestamps, the
reader checks the file's own timestamps first (:func:`dat_first_decrease`,
one blocked pass over a memory map) and refuses an unsorted file with a
``ValueError``: faery's clamped result would be silently wrong, and
``sort=True`` cannot recover it. A drop of more than 2**31 µs is the 32-bit
counter rolling over (after 71.6 min), which faery decodes. EVT 2.0
timestamps are split over time-high and per-event words; there faery's
order is taken as it is. EVT 3.0 packets whose times are computed here are
checked for order like any other records. Polarity is a Rust bool (EVT,
ES); the DAT payload is checked here. What remains per chunk is O(1): the
record layout, ``t`` within int64, the order across chunk boundaries. The
chunks are then joined by one byte copy. Cost: faery's decode, plus for
EVT 3.0 one pass over the 16-bit words (O(words), temporaries of ~30 bytes
per word of one 64 KiB packet); ``experiments/reader_speed.py`` measures
faery alone against :func:`read_prophesee`.
"""

from __future__ import annotations

import functools

import numpy as np

from ..events import check_int
from ..parallel import map_ranges
from ._common import (
    ChunkAssembler,
    EventFile,
    check_path,
    is_rust_panic,
    percent_header_lines,
    resolve_sensor_size,
)
from .evt3 import Evt3Packets

__all__ = [
    "PROPHESEE_FORMATS",
    "dat_first_decrease",
    "iter_prophesee",
    "read_prophesee",
]

#: format name -> what it is.
PROPHESEE_FORMATS = {
    "evt": "Prophesee EVT 2.0 / 3.0 .raw",
    "dat": "Prophesee DAT (cd / 2d events)",
    "es": "Event Stream .es",
}
_EVT_VERSIONS = ("evt2", "evt3")
#: What faery 0.7's decoders guarantee (module docstring), so not re-checked per event.
FAERY_GUARANTEES = frozenset({"sorted", "in_sensor", "polarity"})


def _import_faery():
    try:
        import faery
    except ImportError as err:
        raise ImportError(
            "reading Prophesee .raw/.dat and Event Stream .es files needs faery: "
            "pip install flash-jax[prophesee]  (or pip install faery)"
        ) from err
    return faery


#: What a ``%`` header line of an EVT 2.1 file starts with (lower case).
_EVT21_LINES = ("% evt 2.1", "% format evt21", "% format evt2.1")


def _refuse_evt21(path) -> None:
    """EVT 2.1 (64-bit vectorized words; IMX636/GenX320 can record it) is not
    decoded by faery 0.7.1, which panics on it: refuse it by its header first."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    for line in percent_header_lines(head):
        if line.startswith(_EVT21_LINES):
            raise ValueError(
                f"{path}: this is an EVT 2.1 .raw file ({line!r}), which faery 0.7.1 (the "
                "Prophesee decoder flash_jax uses) does not decode; convert it to DAT with the "
                "Metavision SDK, or record in EVT 3.0"
            )


def _open(fmt, path, sensor_size, evt_version):
    """(faery decoder, declared size or None)."""
    faery = _import_faery()
    if fmt == "evt":
        _refuse_evt21(path)
    try:
        return _open_decoder(faery, fmt, path, sensor_size, evt_version)
    except BaseException as err:
        if not is_rust_panic(err):
            raise
        raise ValueError(
            f"{path}: faery failed on this {PROPHESEE_FORMATS[fmt]} file (a Rust panic: "
            f"{str(err)[:200]}); it cannot be read with faery 0.7.1"
        ) from None


def _open_decoder(faery, fmt, path, sensor_size, evt_version):
    if fmt == "es":
        try:
            decoder = faery.es.Decoder(str(path), 0)
        except Exception as err:
            raise ValueError(f"{path}: not a readable Event Stream file ({err})") from None
        if decoder.event_type not in ("dvs", "atis"):
            raise ValueError(
                f"{path}: Event Stream type {decoder.event_type!r} has no DVS polarity events; "
                "only 'dvs' and 'atis' streams are read"
            )
        return decoder, decoder.dimensions
    module = faery.evt if fmt == "evt" else faery.dat
    if evt_version is not None and fmt == "evt" and evt_version not in _EVT_VERSIONS:
        raise ValueError(f"evt_version must be one of {_EVT_VERSIONS}, got {evt_version!r}")
    version = evt_version if fmt == "evt" else None
    try:
        decoder = module.Decoder(str(path), None, version)
        return decoder, decoder.dimensions
    except Exception as err:
        message = str(err)
        if "no size information" not in message:
            if "no version information" in message:
                raise ValueError(
                    f"{path}: the header does not say whether this is EVT 2.0 or 3.0; "
                    "pass evt_version='evt2' or 'evt3'"
                ) from None
            raise ValueError(
                f"{path}: not a readable {PROPHESEE_FORMATS[fmt]} file ({err})"
            ) from None
    if sensor_size is None:
        raise ValueError(
            f"{path}: the {PROPHESEE_FORMATS[fmt]} header records no sensor size "
            "(Gen3 files do not); pass sensor_size=(width, height), e.g. (640, 480) for Gen3 VGA"
        )
    try:
        decoder = module.Decoder(str(path), tuple(sensor_size), version)
    except Exception as err:
        if "no version information" in str(err):
            raise ValueError(
                f"{path}: the header does not say whether this is EVT 2.0 or 3.0; "
                "pass evt_version='evt2' or 'evt3'"
            ) from None
        raise ValueError(f"{path}: not a readable {PROPHESEE_FORMATS[fmt]} file ({err})") from None
    return decoder, None


def _records(fmt, packet, path, height):
    """faery packet -> (structured records, polarity field name), or None to skip.

    Event Stream rows are flipped here (``y = height - 1 - y``): the format
    counts y from the bottom row, flash_jax from the top.
    """
    if fmt == "evt":
        packet = packet.get("events")
        if packet is None or len(packet) == 0:
            return None
        return packet, "on"
    if len(packet) == 0:
        return None
    if fmt == "dat":
        payload = packet["payload"]
        if payload.max() > 1:
            raise ValueError(
                f"{path}: DAT payload (polarity) must be 0/1, found {int(payload.max())}"
            )
        return packet, "payload"
    if "exposure" in packet.dtype.names:  # ATIS: keep change-detection events only
        packet = packet[~packet["exposure"]]
        if len(packet) == 0:
            return None
        name = "polarity"
    else:
        name = "on"
    y = packet["y"]
    np.subtract(height - 1, y, out=y)  # faery's decoder raised on y >= height: no wrap
    return packet, name


def iter_prophesee(
    path, *, format, sensor_size=None, sort=False, t_range_us=None, evt_version=None, info=None
):
    """Yield validated event chunks (:data:`flash_jax.EVENT_DTYPE`) as faery decodes them.

    Arguments as :func:`read_prophesee`; ``info`` (a dict) receives
    ``sensor_size`` and ``declared_size`` before the first chunk. With
    ``sort=True`` only each chunk is sorted (use :func:`read_prophesee`).
    """
    path = check_path(path)
    fmt = format
    if fmt not in PROPHESEE_FORMATS:
        raise ValueError(f"format must be one of {tuple(PROPHESEE_FORMATS)}, got {fmt!r}")
    decoder, declared = _open(fmt, path, sensor_size, evt_version)
    size = resolve_sensor_size(sensor_size, declared, fmt=PROPHESEE_FORMATS[fmt], path=path)
    if info is not None:
        info.update(sensor_size=size, declared_size=declared)
        if fmt == "evt":
            info["evt_version"] = decoder.version
        elif fmt in ("dat", "es"):
            info["version"] = decoder.version
            info["event_type"] = decoder.event_type
    assembler = ChunkAssembler(sensor_size=size, sort=sort, t_range_us=t_range_us, path=path)
    version = decoder.version if fmt == "evt" else None
    # faery's contract (tested in tests/test_readers_prophesee.py): its decoders return
    # non-decreasing t and raise on x >= width or y >= height of the dimensions they
    # decode with; polarity is a Rust bool (EVT, ES) or the DAT payload checked in
    # _records. Those O(n) checks are then not repeated.
    guaranteed = FAERY_GUARANTEES if tuple(decoder.dimensions) == size else frozenset()
    # EVT3: faery's times are replaced by OpenEB's where they differ (flash_jax.readers.evt3);
    # those can step back, so such packets lose the order guarantee.
    times = None
    height = decoder.dimensions[1]
    try:
        with decoder:
            if fmt == "dat":
                _check_dat_order(path)
            if version == "evt3":
                times = _evt3_packets(path, decoder.dimensions[0])
            while True:
                try:
                    packet = next(decoder)
                except StopIteration:
                    break
                except Exception as err:
                    raise ValueError(
                        f"{path}: faery cannot decode the events ({err}): truncated or corrupt "
                        "file, or a sensor_size smaller than the recording"
                    ) from None
                except BaseException as err:
                    if not is_rust_panic(err):
                        raise
                    raise ValueError(
                        f"{path}: faery failed while decoding (a Rust panic: {str(err)[:200]}); "
                        "this file cannot be read with faery 0.7.1"
                    ) from None
                trusted = guaranteed
                if times is not None and _retime_evt3(times, packet, path):
                    trusted = guaranteed - {"sorted"}
                recs = _records(fmt, packet, path, height)
                if recs is None:
                    continue
                chunk = assembler.add_records(recs[0], p=recs[1], guaranteed=trusted)
                if chunk is not None and len(chunk):
                    yield chunk
                if assembler.past_end:
                    return
            if times is not None and times.words_left():
                raise ValueError(
                    f"{path}: {times.words_left()} EVT3 words are left after faery's last "
                    "packet; the file cannot be read consistently"
                )
    finally:
        if times is not None:
            times.close()


def _evt3_packets(path, width) -> Evt3Packets:
    """The OpenEB time base of an EVT3 file, cut into faery's packets (faery's body starts
    after the leading UTF-8 lines that start with ``%``, which must end at ``% end`` when
    there is one; a ``% t0 N`` line adds N µs, as faery does)."""
    header, _ = _header_end(path)
    with open(path, "rb") as fh:
        faery_end = 0  # faery: every leading line that starts with '%' and is valid UTF-8
        for line in fh:
            try:
                line.decode("utf-8")
            except UnicodeDecodeError:
                break
            if not line.startswith(b"%"):
                break
            faery_end += len(line)
        fh.seek(0)
        head = fh.read(min(faery_end, 1 << 16))
    if faery_end != header:
        raise ValueError(
            f"{path}: the EVT3 data after '% end' starts with a '%' byte, which faery 0.7.1 "
            "reads as a header line; the file cannot be read consistently"
        )
    t0 = 0
    for line in percent_header_lines(head):
        parts = line[1:].replace(";", " ").split()
        if len(parts) > 1 and parts[0] == "t0" and parts[1].isdigit():
            t0 = int(parts[1])
    return Evt3Packets(path, offset=header, width=width, t0=t0)


def _retime_evt3(times: Evt3Packets, packet: dict, path) -> bool:
    """Give the events of one faery EVT3 packet OpenEB's times where faery's differ, in
    place (dropping those before the first TIME_HIGH); whether any were replaced."""
    events = packet.get("events")
    try:
        retimed = times.next_packet(0 if events is None else len(events))
    except ValueError as err:
        raise ValueError(f"{path}: {err}; the file cannot be read consistently") from None
    if retimed is None or events is None:
        return False
    dropped, t = retimed
    events = events[dropped:]
    events["t"] = t
    packet["events"] = events
    return True


def _header_end(path) -> tuple[int, int]:
    """(offset of the first byte after the ``%`` header lines, file size)."""
    with open(path, "rb") as fh:
        while True:
            pos = fh.tell()
            line = fh.readline()
            if not line.startswith(b"%"):
                fh.seek(pos)
                break
            if line.strip() == b"% end":
                break
        header = fh.tell()
        fh.seek(0, 2)
        return header, fh.tell()


#: A DAT timestamp below its predecessor by more than this is the 32-bit µs
#: counter rolling over (faery 0.7 then adds 2**32); by this or less, faery
#: returns it clamped to its predecessor (measured on hand-made files).
_DAT_ROLLOVER = 1 << 31


def dat_first_decrease(path, *, block_events: int = 1 << 16) -> int | None:
    """Index of the first event whose raw DAT timestamp is below its predecessor's,
    or None; a drop of more than 2**31 µs is the 32-bit counter's rollover, not
    a decrease.

    Reads the file's own uint32 timestamps (the first word of each 8-byte
    record, after the ``%`` header lines and the event type and size bytes)
    through a memory map, ``block_events`` at a time: each block of the
    strided column is copied into one reused contiguous buffer and compared
    with its neighbours there; only the drops found are then told apart from
    rollovers (rare: one per 71.6 min). Independent of faery: it is the check
    that faery's clamping of decreasing timestamps would otherwise hide.
    """
    block_events = check_int("block_events", block_events, minimum=1)
    header, size = _header_end(path)
    start = header + 2  # event type byte, event size byte
    n = max(0, (size - start) // 8)
    if n < 2:
        return None
    records = np.memmap(path, dtype="<u4", mode="r", offset=start, shape=(n, 2))
    try:
        scan = functools.partial(_first_dat_drop, records[:, 0], block_events)
        found = map_ranges(scan, n, block=block_events, min_range=4 * block_events)
        return next((i for i in found if i is not None), None)
    finally:
        del records


def _first_dat_drop(t, block_events, lo, hi):
    """:func:`dat_first_decrease` over events ``lo:hi`` (compared with ``lo - 1`` too)."""
    lo = max(1, lo)
    buf = np.empty(min(hi - lo, block_events) + 1, np.uint32)
    drops = np.empty(len(buf) - 1, bool)
    for first in range(lo, hi, block_events):
        stop = min(hi, first + block_events)
        seg = buf[: stop - first + 1]
        np.copyto(seg, t[first - 1 : stop])
        dec = drops[: len(seg) - 1]
        np.less(seg[1:], seg[:-1], out=dec)
        if dec.any():
            i = np.flatnonzero(dec)
            real = seg[i] - seg[i + 1] <= _DAT_ROLLOVER  # uint32: no wrap, seg[i] is larger
            if real.any():
                return first + int(i[np.argmax(real)])
    return None


def _check_dat_order(path) -> None:
    """Refuse a DAT file whose timestamps decrease: faery would clamp them silently."""
    bad = dat_first_decrease(path)
    if bad is not None:
        raise ValueError(
            f"{path}: the DAT timestamps are not sorted (event {bad} is earlier than event "
            f"{bad - 1}); faery returns such timestamps raised to their predecessor's, so "
            "this file cannot be read exactly, with or without sort=True"
        )


def read_prophesee(
    path, *, format, sensor_size=None, sort=False, t_range_us=None, evt_version=None
) -> EventFile:
    """Read a Prophesee ``.raw`` (EVT 2.0/3.0), ``.dat`` or Event Stream ``.es`` file.

    Args:
      path: the file.
      format: ``"evt"``, ``"dat"`` or ``"es"`` (:func:`flash_jax.load_events`
        detects it from the header).
      sensor_size: ``(width, height)``; must equal the header's size when the
        header has one, required when it has none (module docstring).
      sort: sort unsorted timestamps (stable) instead of raising.
      t_range_us: optional ``(t0, t1)`` µs, keeps ``t0 <= t < t1``; decoding
        stops at the first chunk past ``t1`` when the stream is sorted (EVT
        3.0 times can step back: one that falls below ``t1`` again after that
        chunk is not read).
      evt_version: ``"evt2"``/``"evt3"`` for ``.raw`` headers that do not say.

    Returns:
      An :class:`EventFile`; ``metadata`` has ``declared_size`` (None when
      the size came from ``sensor_size=``) and the version/event type.

    Raises:
      FileNotFoundError, ValueError (unreadable header, no size and no
      ``sensor_size``, corrupt data, unsorted, outside the sensor, EVT 3.0
      words that yield another number of events than faery decoded),
      ImportError (no faery).
    """
    if evt_version is not None and not isinstance(evt_version, str):
        raise TypeError(f"evt_version must be 'evt2' or 'evt3', got {evt_version!r}")
    info: dict = {}
    chunks = list(
        iter_prophesee(
            path,
            format=format,
            sensor_size=sensor_size,
            sort=sort,
            t_range_us=t_range_us,
            evt_version=evt_version,
            info=info,
        )
    )
    path = check_path(path)
    events = ChunkAssembler.concatenate(chunks, sort=sort, path=path)
    meta = {"format": format, "path": str(path), **info}
    return EventFile(events, info["sensor_size"], meta)
