"""A small strict NMEA 0183 parser for GPS position fixes.

Only position fixes are kept: ``GGA`` (fix quality > 0) and ``RMC`` (status
``A``), from any talker (``GP``, ``GN``, ``GL``...). Satellite/course
sentences (``GSV``, ``VTG``, ``GSA``) and any other type are skipped. Every
sentence must carry a valid ``*hh`` checksum (XOR of the characters between
``$`` and ``*``); a bad or missing checksum, or a malformed fix, raises
``ValueError`` naming the line, unless ``errors="skip"``.

Times: ``hhmmss.sss`` UTC time of day, parsed exactly to integer µs; a
decrease of more than 12 h is read as crossing midnight. Fix times are
returned **relative to the first fix of the log** (``times_us[0] == 0`` before
any fix is dropped), which is how prior code on Brisbane-Event-VPR aligns
GPS with events (see :mod:`flash_jax.datasets.brisbane`).

Fixes with the same time (a GGA and an RMC of one epoch) are merged (the
first one kept), and fixes that did not move -- closer than ``min_move_m``
(haversine) to the last kept fix -- are dropped, so a stationary vehicle
leaves one fix, the first, per stop.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..checks import check_number

__all__ = ["GpsTrack", "haversine_m", "nmea_checksum", "parse_nmea", "read_nmea"]

EARTH_RADIUS_M = 6_371_008.8
_SKIPPED = ("GSV", "VTG", "GSA")
_DAY_US = 86_400_000_000


@dataclass(frozen=True)
class GpsTrack:
    """Position fixes from an NMEA log.

    Attributes:
      times_us: int64 µs since the first fix of the log, shape ``(k,)``,
        strictly increasing.
      latlon: float64 degrees, shape ``(k, 2)``: latitude (+N), longitude (+E).
      first_fix_utc_us: UTC time of day of the first fix, µs since midnight.
      date: ``"YYYY-MM-DD"`` from the first RMC sentence, or None.
      counts: sentences seen per category (fixes, merged, dropped, skipped...).
    """

    times_us: np.ndarray
    latlon: np.ndarray
    first_fix_utc_us: int
    date: str | None
    counts: dict


def nmea_checksum(body: str) -> str:
    """Two-digit upper-case hex XOR of the characters of ``body`` (between $ and *)."""
    value = 0
    for ch in body.encode("ascii"):
        value ^= ch
    return f"{value:02X}"


def haversine_m(lat1, lon1, lat2, lon2) -> np.ndarray:
    """Great-circle distance in metres between WGS84 points given in degrees."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp = p2 - p1
    dl = np.radians(np.asarray(lon2) - np.asarray(lon1))
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def _time_us(field: str) -> int:
    if len(field) < 6 or not field[:6].isdigit():
        raise ValueError(f"bad time {field!r}")
    hh, mm, ss = int(field[:2]), int(field[2:4]), int(field[4:6])
    frac = field[6:]
    us = 0
    if frac:
        if frac[0] != "." or not frac[1:].isdigit() or len(frac) > 7:
            raise ValueError(f"bad time {field!r}")
        us = int(frac[1:].ljust(6, "0"))
    if hh > 23 or mm > 59 or ss > 60:
        raise ValueError(f"bad time {field!r}")
    return ((hh * 60 + mm) * 60 + ss) * 1_000_000 + us


def _angle(value: str, hemi: str, degree_digits: int, pos: str, neg: str, limit: float):
    if hemi not in (pos, neg) or "." not in value or value.index(".") != degree_digits + 2:
        raise ValueError(f"bad coordinate {value!r} {hemi!r}")
    degrees = int(value[:degree_digits])
    minutes = float(value[degree_digits:])
    if minutes >= 60:
        raise ValueError(f"bad coordinate {value!r} (minutes >= 60)")
    out = degrees + minutes / 60.0
    if out > limit:
        raise ValueError(f"bad coordinate {value!r} (beyond {limit} degrees)")
    return out if hemi == pos else -out


def _parse_sentence(line: str):
    """-> (kind, time_us, lat, lon, date) | ("skip", ...) ; raises ValueError."""
    if not line.startswith("$"):
        raise ValueError("does not start with '$'")
    star = line.rfind("*")
    if star < 0 or len(line) != star + 3:
        raise ValueError("no '*hh' checksum at the end")
    body, given = line[1:star], line[star + 1 :].upper()
    expected = nmea_checksum(body)
    if given != expected:
        raise ValueError(f"checksum {given} does not match the computed {expected}")
    fields = body.split(",")
    kind = fields[0][-3:] if len(fields[0]) == 5 else fields[0]
    if kind == "GGA":
        if len(fields) < 7:
            raise ValueError(f"GGA with {len(fields)} fields")
        if not fields[6].isdigit():
            raise ValueError(f"GGA fix quality {fields[6]!r}")
        if int(fields[6]) == 0 or not fields[2]:
            return ("nofix", None, None, None, None)
        t = _time_us(fields[1])
        lat = _angle(fields[2], fields[3], 2, "N", "S", 90)
        lon = _angle(fields[4], fields[5], 3, "E", "W", 180)
        return ("fix", t, lat, lon, None)
    if kind == "RMC":
        if len(fields) < 10:
            raise ValueError(f"RMC with {len(fields)} fields")
        if fields[2] != "A" or not fields[3]:
            return ("nofix", None, None, None, None)
        t = _time_us(fields[1])
        lat = _angle(fields[3], fields[4], 2, "N", "S", 90)
        lon = _angle(fields[5], fields[6], 3, "E", "W", 180)
        d = fields[9]
        date = None
        if len(d) == 6 and d.isdigit():
            century = "19" if int(d[4:6]) >= 80 else "20"  # two-digit year, GPS era
            date = f"{century}{d[4:6]}-{d[2:4]}-{d[0:2]}"
        return ("fix", t, lat, lon, date)
    return ("skip" if kind in _SKIPPED else "other", None, None, None, None)


def parse_nmea(lines, *, min_move_m: float = 1.0, errors: str = "raise", source="NMEA") -> GpsTrack:
    """Parse NMEA sentences into a :class:`GpsTrack` (rules in the module docstring).

    Args:
      lines: iterable of sentences (str), e.g. an open text file.
      min_move_m: a fix closer than this (metres, haversine) to the last kept
        fix is dropped as "did not move"; 0 drops only exact repeats.
      errors: ``"raise"`` (default) or ``"skip"`` malformed sentences / bad
        checksums (counted in ``counts["bad"]``).
      source: name used in error messages.

    Returns:
      A :class:`GpsTrack`.

    Raises:
      ValueError: a bad sentence with ``errors="raise"``, no fix at all, or
        fix times going backwards (other than across midnight).
    """
    if errors not in ("raise", "skip"):
        raise ValueError(f"errors must be 'raise' or 'skip', got {errors!r}")
    check_number("min_move_m", min_move_m, minimum=0)
    counts = {"fixes": 0, "merged": 0, "not_moved": 0, "skipped": 0, "no_fix": 0, "bad": 0}
    times: list[int] = []
    lats: list[float] = []
    lons: list[float] = []
    first = None
    date = None
    day = 0
    last_raw = None
    for line_no, line in enumerate(lines, start=1):
        line = line.strip()
        if not line:
            continue
        try:
            kind, t, lat, lon, d = _parse_sentence(line)
        except (ValueError, UnicodeEncodeError) as err:
            if errors == "raise":
                raise ValueError(
                    f"{source}, line {line_no}: {err}: {line[:80]!r} "
                    "(pass errors='skip' to skip bad sentences)"
                ) from None
            counts["bad"] += 1
            continue
        if kind in ("skip", "other"):
            counts["skipped"] += 1
            continue
        if kind == "nofix":
            counts["no_fix"] += 1
            continue
        counts["fixes"] += 1
        if date is None and d is not None:
            date = d
        if last_raw is not None and t < last_raw - _DAY_US // 2:
            day += 1  # crossed midnight
        last_raw = t
        t_abs = t + day * _DAY_US
        if first is None:
            first = t_abs
        rel = t_abs - first
        if times and rel <= times[-1]:
            if rel == times[-1]:
                counts["merged"] += 1
                continue
            raise ValueError(
                f"{source}, line {line_no}: fix time goes backwards "
                f"({rel / 1e6:.3f} s after the first fix, previous {times[-1] / 1e6:.3f} s)"
            )
        if times and haversine_m(lats[-1], lons[-1], lat, lon) <= min_move_m:
            if min_move_m > 0 or (lat == lats[-1] and lon == lons[-1]):
                counts["not_moved"] += 1
                continue
        times.append(rel)
        lats.append(lat)
        lons.append(lon)
    if not times:
        raise ValueError(f"{source}: no valid GGA/RMC position fix found")
    return GpsTrack(
        times_us=np.asarray(times, dtype=np.int64),
        latlon=np.column_stack([lats, lons]).astype(np.float64),
        first_fix_utc_us=int(first),
        date=date,
        counts=counts,
    )


def read_nmea(path, *, min_move_m: float = 1.0, errors: str = "raise") -> GpsTrack:
    """Read an ``.nmea`` log (see :func:`parse_nmea`).

    Raises:
      FileNotFoundError: missing file.
      ValueError: as :func:`parse_nmea`, or a file that is not ASCII text.
    """
    path = Path(os.fspath(path))
    if not path.is_file():
        raise FileNotFoundError(f"NMEA log not found: {path}")
    try:
        decode = "strict" if errors == "raise" else "replace"  # replaced bytes fail checksums
        with open(path, encoding="ascii", errors=decode) as fh:
            return parse_nmea(fh, min_move_m=min_move_m, errors=errors, source=str(path))
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not an NMEA text log (byte {err.start} is not ASCII)") from None
