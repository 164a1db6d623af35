"""Brisbane-Event-VPR (Fischer & Milford 2020): traverses, files, GPS ground truth.

DAVIS346 (346x260) on a car, ~8 km route, six traverses. On disk, under one
``root`` folder (the layout of the public releases):

* parquet release (default): ``<bag id>_no_hot_pixels_nobursts_denoised.parquet``
  with columns t, x, y, p, t in absolute Unix µs;
* original release (``release="bag"``): ``<bag id>.bag``, ROS1,
  ``/dvs/events`` as dvs_msgs/EventArray;
* GPS: an NMEA log per traverse, found as ``<bag id>.nmea``,
  ``<traverse>.nmea`` or ``<consumer video>_concat.nmea`` (the name in the
  original release), first match wins.

**Clock alignment.** The NMEA log comes from a consumer camera whose clock is
not the event camera's. Prior code aligns them with one start time per
traverse, ``S`` (Unix seconds, :data:`SYNC_START_S`): the GPS fix at
``tau`` seconds after the *first fix of the log* happened at event time
``S + tau``. So position sample ``i`` gets
``times_us[i] = S_us + tau_i_us`` (integer µs, ``S`` parsed exactly from its
decimal string), on the same clock as the events' absolute Unix µs; lat/lon
at frame times are then linear interpolation (:meth:`Positions.at`).
With ``trim=True`` (default) only events between the first and last GPS
sample are kept, as prior code does, since positions outside are clamped.

Two start-time tables exist in the released code; ``sync_table="parquet"``
(default) is the one of the code released with the parquet files,
``"original"`` the ``video_beginning`` table of the earlier code (the only
one with ``night``). Or pass ``sync_start_s=`` directly.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..events import DAVIS346
from ..readers import load_events
from ..readers.text import parse_decimal_us
from ..traverse import Positions, Traverse
from .nmea import read_nmea

__all__ = ["BAG_IDS", "CONSUMER_VIDEOS", "SYNC_START_S", "TRAVERSES", "load_brisbane"]

#: Traverse name -> recording (bag) id.
BAG_IDS = {
    "sunset1": "dvs_vpr_2020-04-21-17-03-03",
    "sunset2": "dvs_vpr_2020-04-22-17-24-21",
    "daytime": "dvs_vpr_2020-04-24-15-12-03",
    "morning": "dvs_vpr_2020-04-28-09-14-11",
    "sunrise": "dvs_vpr_2020-04-29-06-20-23",
    "night": "dvs_vpr_2020-04-27-18-13-29",
}
TRAVERSES = tuple(BAG_IDS)

#: Traverse name -> consumer-camera video id (names the original ``*_concat.nmea``).
CONSUMER_VIDEOS = {
    "sunset1": "20200421_170039-sunset1",
    "sunset2": "20200422_172431-sunset2",
    "daytime": "20200424_151015-daytime",
    "morning": "20200428_091154-morning",
    "sunrise": "20200429_061912-sunrise",
    "night": "20200427_181204-night",
}

#: Per-traverse sync start times, Unix seconds, as decimal strings (exact).
SYNC_START_S = {
    "parquet": {
        "sunset1": "1587452593.35",
        "sunset2": "1587540271.65",
        "daytime": "1587705136.80",
        "morning": "1588029271.73",
        "sunrise": "1588105240.91",
    },
    "original": {
        "sunset1": "1587452582.35",
        "sunset2": "1587540271.65",
        "daytime": "1587705130.80",
        "morning": "1588029265.73",
        "sunrise": "1588105232.91",
        "night": "1587975221.10",
    },
}
DEFAULT_SYNC_TABLE = "parquet"


def _find(root: Path, names, what: str) -> Path:
    for name in names:
        if (root / name).is_file():
            return root / name
    raise FileNotFoundError(f"no {what} in {root}; looked for {list(names)}")


def _sync_start_us(traverse, sync_table, sync_start_s) -> tuple[int, str]:
    if sync_start_s is not None:
        text = str(sync_start_s)
        return int(parse_decimal_us([text])[0]), "sync_start_s"
    if sync_table not in SYNC_START_S:
        raise ValueError(f"sync_table must be one of {tuple(SYNC_START_S)}, got {sync_table!r}")
    table = SYNC_START_S[sync_table]
    if traverse not in table:
        others = [k for k, v in SYNC_START_S.items() if traverse in v]
        raise ValueError(
            f"the {sync_table!r} sync table has no start time for {traverse!r}; "
            f"use sync_table= one of {others} or pass sync_start_s="
        )
    return int(parse_decimal_us([table[traverse]])[0]), sync_table


def load_brisbane(
    traverse: str,
    *,
    root,
    release: str = "parquet",
    sync_table: str = DEFAULT_SYNC_TABLE,
    sync_start_s=None,
    trim: bool = True,
    min_move_m: float = 1.0,
    nmea_errors: str = "raise",
    sort: bool = False,
) -> Traverse:
    """Load one Brisbane-Event-VPR traverse with GPS ground truth.

    Args:
      traverse: one of :data:`TRAVERSES` (``"sunset1"``...) or its bag id.
      root: folder holding the files (module docstring).
      release: ``"parquet"`` (default) or ``"bag"``.
      sync_table: which :data:`SYNC_START_S` table to use.
      sync_start_s: explicit start time (Unix s, str or number; a str is
        parsed exactly), overriding ``sync_table``.
      trim: keep only events within the GPS sample times.
      min_move_m: NMEA fixes closer than this to the previous kept fix are
        dropped (:func:`flash_jax.datasets.nmea.parse_nmea`).
      nmea_errors: ``"raise"`` or ``"skip"`` bad NMEA sentences.
      sort: sort unsorted event timestamps instead of raising.

    Returns:
      A :class:`Traverse`: events in absolute Unix µs, sensor (346, 260),
      ``Positions(kind="latlon")`` on the event clock; ``metadata`` records
      files, sync start and table, and NMEA counts.

    Raises:
      ValueError: unknown traverse/release/table; FileNotFoundError: files.
    """
    by_bag = {v: k for k, v in BAG_IDS.items()}
    traverse = by_bag.get(traverse, traverse)
    if traverse not in BAG_IDS:
        raise ValueError(f"unknown Brisbane-Event-VPR traverse {traverse!r}; one of {TRAVERSES}")
    if release not in ("parquet", "bag"):
        raise ValueError(f"release must be 'parquet' or 'bag', got {release!r}")
    root = Path(os.fspath(root))
    if not root.is_dir():
        raise FileNotFoundError(f"Brisbane-Event-VPR root folder not found: {root}")
    bag_id = BAG_IDS[traverse]
    sync_us, sync_source = _sync_start_us(traverse, sync_table, sync_start_s)
    nmea_path = _find(
        root,
        [f"{bag_id}.nmea", f"{traverse}.nmea", f"{CONSUMER_VIDEOS[traverse]}_concat.nmea"],
        f"NMEA log for {traverse}",
    )
    track = read_nmea(nmea_path, min_move_m=min_move_m, errors=nmea_errors)
    times_us = sync_us + track.times_us
    positions = Positions(times_us=times_us.astype("f8"), values=track.latlon, kind="latlon")
    if release == "parquet":
        events_path = _find(
            root, [f"{bag_id}_no_hot_pixels_nobursts_denoised.parquet"], f"events of {traverse}"
        )
    else:
        events_path = _find(root, [f"{bag_id}.bag"], f"events of {traverse}")
    t_range = (int(times_us[0]), int(times_us[-1]) + 1) if trim else None
    ev = load_events(events_path, sensor_size=DAVIS346, sort=sort, t_range_us=t_range)
    meta = {
        "dataset": "brisbane",
        "bag_id": bag_id,
        "events_file": str(events_path),
        "nmea_file": str(nmea_path),
        "sync_start_us": sync_us,
        "sync_source": sync_source,
        "alignment": "position t_us = sync_start_us + (fix time - first fix time)",
        "nmea_counts": track.counts,
        "gps_date": track.date,
        "trimmed_to_gps": bool(trim),
        "reader": ev.metadata,
    }
    return Traverse(traverse, ev.events, DAVIS346, positions, meta)
