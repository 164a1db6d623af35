"""Tests of the strict NMEA parser (flash_jax.datasets.nmea)."""

from __future__ import annotations

from functools import reduce

import numpy as np
import pytest

from flash_jax.datasets.nmea import haversine_m, nmea_checksum, parse_nmea, read_nmea

# Textbook sentences with their published checksums (NMEA 0183 references).
GGA_REF = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47"
RMC_REF = "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"


def sentence(body: str) -> str:
    """Wrap a body with an independently computed checksum."""
    return f"${body}*{reduce(lambda a, c: a ^ ord(c), body, 0):02X}"


def gga(hhmmss, lat, ns, lon, ew, quality=1):
    return sentence(f"GPGGA,{hhmmss},{lat},{ns},{lon},{ew},{quality},08,0.9,10.0,M,46.9,M,,")


def rmc(hhmmss, lat, ns, lon, ew, status="A", date="210420"):
    return sentence(f"GPRMC,{hhmmss},{status},{lat},{ns},{lon},{ew},10.0,90.0,{date},,,A")


def test_checksum_of_published_sentences():
    assert nmea_checksum(GGA_REF[1:-3]) == "47"
    assert nmea_checksum(RMC_REF[1:-3]) == "6A"


def test_published_sentences_parse_to_known_coordinates():
    track = parse_nmea([GGA_REF, RMC_REF])
    # 48 deg 07.038 min N, 11 deg 31.000 min E; RMC of the same epoch is merged
    np.testing.assert_allclose(track.latlon, [[48 + 7.038 / 60, 11 + 31 / 60]], rtol=0, atol=1e-12)
    assert track.times_us.tolist() == [0]
    assert track.first_fix_utc_us == (12 * 3600 + 35 * 60 + 19) * 10**6
    assert track.date == "1994-03-23"
    assert track.counts["merged"] == 1


def test_skips_satellite_sentences_and_southern_western_hemispheres():
    lines = [
        sentence("GPGSV,3,1,11,03,03,111,00,04,15,270,00,06,01,010,00,13,06,292,00"),
        sentence("GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1"),
        gga("070000.00", "2728.0000", "S", "15300.6000", "E"),
        sentence("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K"),
        rmc("070001.50", "2728.0060", "S", "15300.6000", "W"),
    ]
    track = parse_nmea(lines)
    assert track.counts["skipped"] == 3
    assert track.times_us.tolist() == [0, 1_500_000]
    np.testing.assert_allclose(track.latlon[0], [-(27 + 28 / 60), 153 + 0.6 / 60])
    np.testing.assert_allclose(track.latlon[1], [-(27 + 28.006 / 60), -(153 + 0.6 / 60)])


def test_drops_fixes_that_did_not_move_and_void_fixes():
    lines = [
        gga("100000", "2728.0000", "S", "15300.0000", "E"),
        gga("100001", "2728.0000", "S", "15300.0000", "E"),  # stationary
        gga("100002", "2728.0003", "S", "15300.0000", "E"),  # 0.56 m: below 1 m
        gga("100003", "2728.0100", "S", "15300.0000", "E"),  # 18.5 m
        gga("100004", "2728.0200", "S", "15300.0000", "E", quality=0),  # no fix
        rmc("100005", "2728.0300", "S", "15300.0000", "E", status="V"),  # void
    ]
    track = parse_nmea(lines)
    assert track.times_us.tolist() == [0, 3_000_000]
    assert track.counts["not_moved"] == 2 and track.counts["no_fix"] == 2
    d = haversine_m(*track.latlon[0], *track.latlon[1])
    assert abs(d - 0.01 / 60 * np.pi / 180 * 6_371_008.8) < 1e-6
    keep_all = parse_nmea(lines, min_move_m=0.0)
    assert keep_all.times_us.tolist() == [0, 2_000_000, 3_000_000]


def test_midnight_crossing():
    lines = [
        gga("235959.5", "2728.0000", "S", "15300.0000", "E"),
        gga("000000.5", "2728.0100", "S", "15300.0000", "E"),
    ]
    assert parse_nmea(lines).times_us.tolist() == [0, 1_000_000]


@pytest.mark.parametrize(
    "line, match",
    [
        (GGA_REF[:-2] + "48", "checksum 48 does not match the computed 47"),
        (GGA_REF[:-3], "no '\\*hh' checksum"),
        ("GPGGA,123519" + GGA_REF[13:], "does not start with"),
        (
            sentence("GPGGA,123519,4807.038,X,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
            "bad coordinate",
        ),
        (sentence("GPGGA,126519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "bad time"),
        (sentence("GPRMC,123519,A,4807.038,N"), "RMC with 5 fields"),
    ],
    ids=["bad-checksum", "no-checksum", "no-dollar", "bad-hemisphere", "bad-time", "short-rmc"],
)
def test_strict_errors_name_the_line(line, match):
    good = gga("100000", "2728.0000", "S", "15300.0000", "E")
    with pytest.raises(ValueError, match=f"line 2: {match}"):
        parse_nmea([good, line])
    track = parse_nmea([good, line], errors="skip")
    assert track.counts["bad"] == 1 and len(track.times_us) == 1


def test_backwards_time_and_empty_log():
    lines = [
        gga("100010", "2728.0000", "S", "15300.0000", "E"),
        gga("100005", "2728.0100", "S", "15300.0000", "E"),
    ]
    with pytest.raises(ValueError, match="backwards"):
        parse_nmea(lines)
    with pytest.raises(ValueError, match="no valid GGA/RMC"):
        parse_nmea([sentence("GPGSV,1,1,00")])


def test_read_nmea_file(tmp_path):
    path = tmp_path / "log.nmea"
    path.write_text(
        "\n".join(
            [
                gga("100000", "2728.0000", "S", "15300.0000", "E"),
                rmc("100002", "2728.0100", "S", "15300.0000", "E"),
            ]
        )
        + "\n"
    )
    track = read_nmea(path)
    assert track.times_us.tolist() == [0, 2_000_000] and track.date == "2020-04-21"
    with pytest.raises(FileNotFoundError):
        read_nmea(tmp_path / "missing.nmea")
    path.write_bytes(path.read_bytes() + b"$GP\xff\xfe*00\n")
    with pytest.raises(ValueError, match="not an NMEA text log"):
        read_nmea(path)
    assert len(read_nmea(path, errors="skip").times_us) == 2
