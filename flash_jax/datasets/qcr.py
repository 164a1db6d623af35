"""QCR-Event-VPR (Milford et al.): indoor robot traverses and place annotations.

DAVIS346 (346x260) on a robot, ~160 m indoor route, 16 traverses. On disk,
under ``root``: ``bags_<date-time>_denoised.parquet`` per traverse (columns
t, x, y, p; t in absolute Unix µs).

**Ground truth** is route progress. An annotation table marks, per
traverse, when the robot passes each of the same 11 places; progress (in
percent) is interpolated linearly between them (:meth:`Positions.at`). The
table is a CSV with columns ``traverse, place, percent, time_s, offset_s,
status``; ``time_s`` counts seconds after (first event of the parquet +
``offset_s``). The package ships :data:`ANNOTATIONS` (``data/qcr_places.csv``),
whose header documents every column. Read it before trusting it: the place
percents are an **assumption** (evenly spaced 0, 10, ..., 100), three
traverses carry times transcribed from public prior code
(``status=prior-code``), and the others are placeholder rows with no time
(``status=missing``), which refuse to load: pass ``annotations=`` your own
table. With ``trim=True`` (default) only events between the first and last
annotated place are kept (outside them the progress would be clamped).
"""

from __future__ import annotations

import csv
import os
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from ..events import DAVIS346
from ..readers import load_events
from ..traverse import Positions, Traverse

__all__ = ["ANNOTATIONS", "N_PLACES", "TRAVERSES", "load_qcr", "read_annotations"]

#: The annotation table shipped with the package.
ANNOTATIONS = Path(__file__).with_name("data") / "qcr_places.csv"
N_PLACES = 11
_COLUMNS = ("traverse", "place", "percent", "time_s", "offset_s", "status")

#: The 16 traverses of the parquet release, as ``bags_<date-time>``.
TRAVERSES = (
    "bags_2021-08-19-08-25-42",
    "bags_2021-08-19-08-28-43",
    "bags_2021-08-19-09-45-28",
    "bags_2021-08-20-10-19-45",
    "bags_2021-08-20-09-52-59",
    "bags_2021-08-20-09-49-58",
    "bags_2021-10-21-10-32-55",
    "bags_2021-10-21-10-36-59",
    "bags_2021-10-25-13-16-08",
    "bags_2021-10-25-13-32-00",
    "bags_2021-10-26-15-41-37",
    "bags_2021-10-26-15-56-15",
    "bags_2021-10-27-08-22-34",
    "bags_2022-03-28-11-51-26",
    "bags_2022-03-28-12-01-42",
    "bags_2022-03-28-12-03-44",
)


def _us(text: str, what: str) -> int:
    try:
        value = Decimal(text) * 1_000_000
    except InvalidOperation:
        raise ValueError(f"{what}: {text!r} is not a number") from None
    if not value.is_finite():
        raise ValueError(f"{what}: {text!r} is not finite")
    return int(value.to_integral_value())


def read_annotations(path=ANNOTATIONS) -> dict[str, dict]:
    """Read an annotation table (format in the module docstring).

    Returns:
      ``{traverse: {"place": int (k,), "percent": float (k,), "time_us":
      int (k,) or None when any time is missing, "offset_us": int,
      "status": set}}``, rows ordered by place.

    Raises:
      FileNotFoundError, ValueError (missing columns, bad numbers, duplicate
      places).
    """
    path = Path(os.fspath(path))
    if not path.is_file():
        raise FileNotFoundError(f"annotation table not found: {path}")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = csv.DictReader(line for line in fh if not line.lstrip().startswith("#"))
        missing = [c for c in _COLUMNS if c not in (rows.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing column(s) {missing}; has {rows.fieldnames}")
        table: dict[str, list] = {}
        for n, row in enumerate(rows, start=1):
            table.setdefault(row["traverse"].strip(), []).append((n, row))
    out = {}
    for name, items in table.items():
        places, percents, times, offsets, status = [], [], [], set(), set()
        for n, row in items:
            where = f"{path}, row {n} ({name})"
            try:
                places.append(int(row["place"]))
                percents.append(float(row["percent"]))
            except ValueError:
                raise ValueError(
                    f"{where}: bad place/percent {row['place']!r}/{row['percent']!r}"
                ) from None
            t, off = row["time_s"].strip(), row["offset_s"].strip()
            times.append(None if not t else _us(t, where))
            offsets.add(_us(off, where) if off else None)
            status.add(row["status"].strip())
        if len(set(places)) != len(places):
            raise ValueError(f"{path}: traverse {name} lists a place twice: {sorted(places)}")
        order = np.argsort(places)
        known = [o for o in offsets if o is not None]
        if len(known) > 1:
            raise ValueError(f"{path}: traverse {name} has several offset_s values")
        complete = all(t is not None for t in times)
        out[name] = {
            "place": np.asarray(places)[order],
            "percent": np.asarray(percents, dtype=np.float64)[order],
            "time_us": np.asarray(times, dtype=np.int64)[order] if complete else None,
            "offset_us": known[0] if known else 0,
            "status": status,
        }
    return out


def load_qcr(
    traverse: str, *, root, annotations=None, trim: bool = True, sort: bool = False
) -> Traverse:
    """Load one QCR-Event-VPR traverse with route-progress ground truth.

    Args:
      traverse: ``"bags_<date-time>"`` or just ``"<date-time>"``.
      root: folder holding ``bags_<date-time>_denoised.parquet``.
      annotations: path of an annotation table; default :data:`ANNOTATIONS`.
      trim: keep only events between the first and last annotated place.
      sort: sort unsorted event timestamps instead of raising.

    Returns:
      A :class:`Traverse` with ``Positions(kind="percent")``; position
      ``i`` is at ``t_first_event + offset_us + time_us[i]`` (event clock).

    Raises:
      FileNotFoundError: missing folder/file/table. ValueError: unknown
      traverse, no complete annotation for it, non-increasing times.
    """
    name = traverse if traverse.startswith("bags_") else f"bags_{traverse}"
    root = Path(os.fspath(root))
    if not root.is_dir():
        raise FileNotFoundError(f"QCR-Event-VPR root folder not found: {root}")
    table_path = ANNOTATIONS if annotations is None else Path(os.fspath(annotations))
    table = read_annotations(table_path)
    if name not in table:
        raise ValueError(
            f"traverse {name!r} is not in the annotation table {table_path} "
            f"(it has {sorted(table)}); pass annotations= a table that lists it"
        )
    ann = table[name]
    if ann["time_us"] is None:
        raise ValueError(
            f"{table_path} has no annotated times for {name} (status {sorted(ann['status'])}): "
            "the real annotation times are not available here; pass annotations= your own "
            "table (format: flash_jax.datasets.qcr module docstring)"
        )
    if np.any(np.diff(ann["time_us"]) <= 0):
        raise ValueError(f"{table_path}: the place times of {name} do not increase strictly")
    events_path = root / f"{name}_denoised.parquet"
    ev = load_events(events_path, sensor_size=DAVIS346, sort=sort)
    if len(ev.events) == 0:
        raise ValueError(f"{events_path} holds no events")
    t_first = int(ev.events["t"][0])
    times_us = t_first + ann["offset_us"] + ann["time_us"]
    positions = Positions(times_us=times_us.astype("f8"), values=ann["percent"], kind="percent")
    events = ev.events
    if trim:
        t = events["t"]
        events = events[np.searchsorted(t, times_us[0]) : np.searchsorted(t, times_us[-1] + 1)]
    meta = {
        "dataset": "qcr",
        "events_file": str(events_path),
        "annotations": str(table_path),
        "annotation_status": sorted(ann["status"]),
        "first_event_us": t_first,
        "offset_us": ann["offset_us"],
        "trimmed_to_annotations": bool(trim),
        "reader": ev.metadata,
    }
    return Traverse(name, events, DAVIS346, positions, meta)
