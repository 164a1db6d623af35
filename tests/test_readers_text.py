"""Text readers: rpg_e2vid output, integer-µs CSV, unit sniffing, fast path == line reader."""

from __future__ import annotations

import zipfile
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from flash_jax.readers import iter_events, load_events
from flash_jax.readers import text as text_reader

PHASES = [Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink]


def half_up_us(text, unit="s"):
    """Independent reference: exact rational value, rounded half up to the microsecond."""
    value = Fraction(text) * (10**6 if unit == "s" else 1)
    return int(value + Fraction(1, 2))


def test_e2vid_text_with_header_and_12_decimals(tmp_path):
    # The layout of rpg_e2vid's extract_events_from_rosbag.py: "width height", then t x y p.
    lines = [
        "1589163147.368868112564 10 20 1",
        "1589163147.368868500000 11 21 0",
        "1589163147.368869499999 12 22 1",
        "1589163148.000000000000 13 23 0",
    ]
    path = tmp_path / "events.txt"
    path.write_text("346 260\n" + "\n".join(lines) + "\n")
    out = load_events(path)
    assert out.sensor_size == (346, 260) and out.metadata["header"] == (346, 260)
    assert out.metadata["time_unit"] == "s"
    want = [half_up_us(ln.split()[0]) for ln in lines]
    assert want == [1589163147368868, 1589163147368869, 1589163147368869, 1589163148000000]
    assert out.events["t"].tolist() == want
    assert out.events["x"].tolist() == [10, 11, 12, 13]
    # Its default output is a zip of that text: read as the text, not taken for .npz.
    zpath = tmp_path / "events.zip"
    with zipfile.ZipFile(zpath, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.write(path, "events.txt")
    zout = load_events(zpath)
    assert zout.metadata["format"] == "text" and zout.metadata["member"] == "events.txt"
    np.testing.assert_array_equal(zout.events, out.events)
    two = tmp_path / "two.zip"
    with zipfile.ZipFile(two, "w") as zf:
        zf.writestr("a.txt", "346 260\n")
        zf.writestr("b.txt", "346 260\n")
    with pytest.raises(ValueError, match="exactly one file"):
        load_events(two)


def test_integer_microsecond_csv_is_sniffed(tmp_path):
    path = tmp_path / "ev.csv"
    path.write_text("913716224,35,443,1\n913716230,36,440,0\n914716224,1,2,1\n")
    out = load_events(path, sensor_size=(640, 480))
    assert out.metadata["time_unit"] == "us"
    assert out.events["t"].tolist() == [913716224, 913716230, 914716224]
    # Seconds may still be forced.
    forced = load_events(path, sensor_size=(640, 480), time_unit="s")
    assert forced.events["t"][0] == 913716224 * 10**6
    short = tmp_path / "short.csv"
    short.write_text("100,1,2,1\n200,1,2,0\n")
    with pytest.raises(ValueError, match="pass time_unit='s' or time_unit='us'"):
        load_events(short, sensor_size=(640, 480))
    assert load_events(short, sensor_size=(640, 480), time_unit="us").events["t"].tolist() == [
        100,
        200,
    ]


@pytest.mark.parametrize(
    "body, column",
    [("0.1 123456789012345678901 2 1\n", "x"), ("0.1 1 2 1\n0.2 1 99999999999999999999 1\n", "y")],
)
def test_twenty_digit_columns_are_named_errors(tmp_path, body, column):
    path = tmp_path / "e.txt"
    path.write_text(body)
    with pytest.raises(ValueError, match=rf"e\.txt: column {column} .*overflows int64"):
        load_events(path, sensor_size=(10, 10))


def test_twenty_digit_timestamp_is_a_named_error(tmp_path):
    path = tmp_path / "e.txt"
    path.write_text("12345678901234567890.5 1 2 1\n")
    with pytest.raises(ValueError, match=r"e\.txt: .*overflows int64 microseconds"):
        load_events(path, sensor_size=(10, 10))
    path.write_text("12345678901234.5 1 2 1\n")  # fits int64 seconds, not int64 µs
    with pytest.raises(ValueError, match=r"e\.txt: .*overflow int64 microseconds"):
        load_events(path, sensor_size=(10, 10))


def test_comment_lines_after_the_start_use_the_line_reader(tmp_path):
    path = tmp_path / "e.txt"
    path.write_text("# header\n0.1 1 2 1\n# mid-file comment\n0.2  3 4 0\n0.3,5,6,1\n")
    assert load_events(path, sensor_size=(10, 10)).events["t"].tolist() == [
        100000,
        200000,
        300000,
    ]


@st.composite
def text_files(draw):
    n = draw(st.integers(1, 60))
    unit = draw(st.sampled_from(["s", "us"]))
    decimals = draw(st.sampled_from([0, 3, 6, 9, 12]))
    int_digits = draw(st.integers(1, 10))
    base = draw(st.integers(0, 10**int_digits - 1))
    steps = draw(st.lists(st.integers(0, 10 ** (decimals + 1)), min_size=n, max_size=n))
    scaled = np.cumsum(steps).tolist()
    texts = []
    for v in scaled:
        total = base * 10**decimals + v
        whole, frac = divmod(total, 10**decimals) if decimals else (total, 0)
        texts.append(f"{whole}.{frac:0{decimals}d}" if decimals else str(whole))
    sep = draw(st.sampled_from([" ", ","]))
    coords = draw(st.lists(st.tuples(st.integers(0, 9), st.integers(0, 9), st.integers(0, 1))))
    coords = (coords * n)[:n] if coords else [(0, 0, 1)] * n
    lines = [sep.join([t, str(x), str(y), str(p)]) for t, (x, y, p) in zip(texts, coords)]
    return unit, texts, lines


@settings(max_examples=60, deadline=None, phases=PHASES)
@given(text_files(), st.integers(1, 40))
def test_fast_path_equals_line_reader_and_fraction_reference(tmp_path_factory, case, chunk):
    """Property: pyarrow fast path, line reader and the Fraction reference agree exactly."""
    unit, texts, lines = case
    path = tmp_path_factory.mktemp("txt") / "e.txt"
    path.write_text("\n".join(lines) + "\n")
    want = [half_up_us(t, unit) for t in texts]
    fast = load_events(path, sensor_size=(10, 10), time_unit=unit, chunk_lines=chunk)
    assert fast.events["t"].tolist() == want
    # The line reader on the same file (forced by a mid-file comment line).
    slow_path = path.with_name("slow.txt")
    slow_path.write_text(lines[0] + "\n# force the line reader\n" + "\n".join(lines[1:]) + "\n")
    slow = load_events(slow_path, sensor_size=(10, 10), time_unit=unit, chunk_lines=chunk)
    np.testing.assert_array_equal(slow.events, fast.events)
    parts = list(iter_events(path, chunk_events=chunk, sensor_size=(10, 10), time_unit=unit))
    np.testing.assert_array_equal(np.concatenate(parts), fast.events)


def test_parse_decimal_us_accepts_many_decimals():
    got = text_reader.parse_decimal_us(["1.0000004999999", "1.0000005", "0.000000500"])
    assert got.tolist() == [1000000, 1000001, 1]


def test_dat_extension_without_a_percent_header_is_text(tmp_path):
    path = tmp_path / "events.dat"
    path.write_text("0.5 1 2 1\n0.75 3 4 0\n")
    out = load_events(path, sensor_size=(10, 10))
    assert out.metadata["format"] == "text"
    assert out.events["t"].tolist() == [500000, 750000]
