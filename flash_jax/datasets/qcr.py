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
whose header documents every column and its provenance: seven traverses
(:data:`ANNOTATED`) carry times transcribed from the public Sparse-Event-VPR
code (``status=prior-code``; repository Tobias-Fischer/sparse-event-vpr,
``src/sparse_event_vpr/constants.py``, commit 4d5dd360), the other nine are
placeholder rows with no time (``status=missing``), which refuse to load:
pass ``annotations=`` your own table. With ``trim=True`` (default) only
events between the first and last annotated place are kept (outside them the
progress would be clamped).

**Place percents.** The route distances between the 11 places are not
published, so the percent of each place is a choice (``place_percent=``,
:data:`PLACE_PERCENTS`):

* ``"mean-fraction"`` (default): place ``k``'s percent is its time fraction
  ``100 * (t_k - t_0) / (t_10 - t_0)`` averaged over every traverse of the
  table with complete times. A place is one physical spot, so it must have
  one percent in every traverse (otherwise a reference and a query at the
  same spot differ in "progress"); a traverse's time fraction equals the
  route fraction only at constant speed, and averaging over the traverses
  (seven in the shipped table, two speeds) averages out their speed
  changes. For the shipped table: 0, 4.25, 8.64, 20.07, 36.71, 48.83,
  63.90, 77.53, 91.74, 96.45, 100 (spread across traverses up to 2.7
  points, at place 6).
* ``"time-fraction"``: each traverse's own time fraction (what the prior
  code does; the same place then has e.g. 70.3 % in the slow traverse
  12-03-44 and 62.0 % in 08-28-43).
* ``"table"``: the table's ``percent`` column (in the shipped table the
  evenly spaced assumption 0, 10, ..., 100; use it for a table of your own
  with measured percents).

How much Recall@1 moves between these choices on QCR-like synthetic
traverses: ``experiments/results/qcr_place_percent/qcr_place_percent.csv``.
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

__all__ = [
    "ANNOTATED",
    "ANNOTATIONS",
    "N_PLACES",
    "PLACE_PERCENTS",
    "TRAVERSES",
    "load_qcr",
    "place_percents",
    "read_annotations",
]

#: The annotation table shipped with the package.
ANNOTATIONS = Path(__file__).with_name("data") / "qcr_places.csv"
N_PLACES = 11
_COLUMNS = ("traverse", "place", "percent", "time_s", "offset_s", "status")

#: The choices of ``place_percent`` (module docstring), the default first.
PLACE_PERCENTS = ("mean-fraction", "time-fraction", "table")

#: The traverses with annotated times in the shipped table (prior code).
ANNOTATED = (
    "bags_2021-08-19-08-25-42",
    "bags_2021-08-19-08-28-43",
    "bags_2021-08-19-09-45-28",
    "bags_2021-08-20-10-19-45",
    "bags_2022-03-28-11-51-26",
    "bags_2022-03-28-12-01-42",
    "bags_2022-03-28-12-03-44",
)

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


def _time_fraction(ann: dict) -> np.ndarray:
    t = ann["time_us"].astype(np.float64)
    return 100.0 * (t - t[0]) / (t[-1] - t[0])


def place_percents(
    table: dict[str, dict], traverse: str, *, place_percent: str = "mean-fraction"
) -> np.ndarray:
    """The route percent of each annotated place of ``traverse`` (module docstring).

    Args:
      table: from :func:`read_annotations`.
      traverse: a traverse of the table with complete times.
      place_percent: one of :data:`PLACE_PERCENTS`.

    Returns:
      float64 ``(k,)``, in the order of ``table[traverse]["place"]``.

    Raises:
      ValueError: unknown choice; a traverse without complete, strictly
        increasing times; ``"mean-fraction"`` with traverses that list
        different places.
    """
    if place_percent not in PLACE_PERCENTS:
        raise ValueError(f"place_percent must be one of {PLACE_PERCENTS}, got {place_percent!r}")
    ann = table[traverse]
    if place_percent == "table":
        return ann["percent"].copy()
    if ann["time_us"] is None or np.any(np.diff(ann["time_us"]) <= 0):
        raise ValueError(f"{traverse}: place times missing or not strictly increasing")
    if place_percent == "time-fraction":
        return _time_fraction(ann)
    places = ann["place"].tolist()
    fractions = []
    for name, other in table.items():
        if other["time_us"] is None:
            continue
        if other["place"].tolist() != places:
            raise ValueError(
                f"place_percent='mean-fraction' needs the same places in every annotated "
                f"traverse: {name} has {other['place'].tolist()}, {traverse} has {places}"
            )
        if np.any(np.diff(other["time_us"]) <= 0):
            raise ValueError(f"the place times of {name} do not increase strictly")
        fractions.append(_time_fraction(other))
    return np.mean(fractions, axis=0)


def load_qcr(
    traverse: str,
    *,
    root,
    annotations=None,
    trim: bool = True,
    sort: bool = False,
    place_percent: str = "mean-fraction",
) -> Traverse:
    """Load one QCR-Event-VPR traverse with route-progress ground truth.

    Args:
      traverse: ``"bags_<date-time>"`` or just ``"<date-time>"``.
      root: folder holding ``bags_<date-time>_denoised.parquet``.
      annotations: path of an annotation table; default :data:`ANNOTATIONS`.
      trim: keep only events between the first and last annotated place.
      sort: sort unsorted event timestamps instead of raising.
      place_percent: how the places' percents are chosen, one of
        :data:`PLACE_PERCENTS` (module docstring); default
        ``"mean-fraction"``.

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
    percent = place_percents(table, name, place_percent=place_percent)
    positions = Positions(times_us=times_us.astype("f8"), values=percent, kind="percent")
    events = ev.events
    if trim:
        t = events["t"]
        events = events[np.searchsorted(t, times_us[0]) : np.searchsorted(t, times_us[-1] + 1)]
    meta = {
        "dataset": "qcr",
        "events_file": str(events_path),
        "annotations": str(table_path),
        "annotation_status": sorted(ann["status"]),
        "place_percent": place_percent,
        "place_percents": percent.tolist(),
        "first_event_us": t_first,
        "offset_us": ann["offset_us"],
        "trimmed_to_annotations": bool(trim),
        "reader": ev.metadata,
    }
    return Traverse(name, events, DAVIS346, positions, meta)
