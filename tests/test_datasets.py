"""Tests of flash_jax.datasets on tiny files in the real on-disk layouts."""

from __future__ import annotations

from functools import reduce

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from flash_jax.datasets import load_traverse, read_annotations
from flash_jax.datasets.brisbane import SYNC_START_S
from flash_jax.datasets.qcr import ANNOTATED, ANNOTATIONS, TRAVERSES, place_percents

SYNC_SUNSET1_US = 1_587_452_593_350_000  # 1587452593.35 s, the default table


def nmea_line(body):
    return f"${body}*{reduce(lambda a, c: a ^ ord(c), body, 0):02X}"


def write_events(path, t, seed=0):
    rng = np.random.default_rng(seed)
    n = len(t)
    table = pa.table(
        {
            "t": np.asarray(t, dtype=np.int64),
            "x": rng.integers(0, 346, n).astype(np.int16),
            "y": rng.integers(0, 260, n).astype(np.int16),
            "p": rng.integers(0, 2, n).astype(np.int8),
        }
    )
    pq.write_table(table, path, row_group_size=64)


def write_brisbane(root, *, name="sunset1", bag="dvs_vpr_2020-04-21-17-03-03"):
    # Fixes every second from 07:03:10 UTC, moving north 0.001 min (~1.85 m) per
    # second except a stop at 07:03:12-07:03:13; with GSV/VTG/GSA noise between.
    lines = []
    lat_min = [28.0000, 28.0010, 28.0020, 28.0020, 28.0020, 28.0030]
    for k, lm in enumerate(lat_min):
        hhmmss = f"0703{10 + k:02d}.00"
        lines.append(nmea_line("GPGSV,1,1,04,01,40,083,46,02,17,308,41,12,07,344,39,14,22,228,45"))
        lines.append(
            nmea_line(f"GPGGA,{hhmmss},27{lm:07.4f},S,15300.0000,E,1,08,0.9,20.0,M,40.0,M,,")
        )
        lines.append(nmea_line(f"GPRMC,{hhmmss},A,27{lm:07.4f},S,15300.0000,E,33.0,0.0,210420,,,A"))
        lines.append(nmea_line("GPVTG,0.0,T,,M,33.0,N,61.1,K,A"))
        lines.append(nmea_line("GPGSA,A,3,01,02,12,14,,,,,,,,,1.8,1.0,1.5"))
    (root / f"{name}.nmea").write_text("\n".join(lines) + "\n")
    # Events from 1 s before the sync start to 7 s after it.
    t = SYNC_SUNSET1_US + np.arange(-1_000_000, 7_000_000, 10_000)
    write_events(root / f"{bag}_no_hot_pixels_nobursts_denoised.parquet", t)
    return t


def test_brisbane_layout_alignment_and_positions(tmp_path):
    t_all = write_brisbane(tmp_path)
    trav = load_traverse("brisbane", "sunset1", root=tmp_path)
    assert trav.name == "sunset1" and trav.sensor_size == (346, 260)
    assert trav.positions.kind == "latlon"
    # kept fixes: 0 s, 1 s, 2 s (stop at 3 s and 4 s dropped), 5 s after the first fix
    expected_t = SYNC_SUNSET1_US + np.array([0, 1, 2, 5]) * 1_000_000
    np.testing.assert_array_equal(trav.positions.times_us, expected_t.astype(float))
    lat = -(27 + np.array([28.0000, 28.0010, 28.0020, 28.0030]) / 60)
    np.testing.assert_allclose(trav.positions.values[:, 0], lat, rtol=0, atol=1e-12)
    np.testing.assert_allclose(trav.positions.values[:, 1], 153.0)
    # frame halfway between the 1 s and 2 s fixes -> halfway latitude
    mid = trav.positions.at([SYNC_SUNSET1_US + 1_500_000])[0, 0]
    assert abs(mid - (lat[1] + lat[2]) / 2) < 1e-12
    # trimmed to the GPS span [sync, sync + 5 s]
    keep = (t_all >= expected_t[0]) & (t_all <= expected_t[-1])
    np.testing.assert_array_equal(trav.events["t"], t_all[keep])
    assert trav.metadata["sync_start_us"] == SYNC_SUNSET1_US
    assert trav.metadata["nmea_counts"]["skipped"] == 18


def test_brisbane_sync_tables_and_untrimmed(tmp_path):
    t_all = write_brisbane(tmp_path)
    alt = load_traverse("brisbane", "sunset1", root=tmp_path, sync_table="original", trim=False)
    assert alt.metadata["sync_start_us"] == 1_587_452_582_350_000
    assert alt.positions.times_us[0] == 1_587_452_582_350_000.0
    np.testing.assert_array_equal(alt.events["t"], t_all)
    explicit = load_traverse("brisbane", "sunset1", root=tmp_path, sync_start_s="1587452593.36")
    assert explicit.positions.times_us[0] == SYNC_SUNSET1_US + 10_000
    assert set(SYNC_START_S["original"]) - set(SYNC_START_S["parquet"]) == {"night"}


def test_brisbane_errors(tmp_path):
    write_brisbane(tmp_path)
    with pytest.raises(ValueError, match="unknown Brisbane-Event-VPR traverse 'dusk'"):
        load_traverse("brisbane", "dusk", root=tmp_path)
    with pytest.raises(ValueError, match=r"no start time for 'night'.*\['original'\]"):
        load_traverse("brisbane", "night", root=tmp_path)
    with pytest.raises(FileNotFoundError, match="NMEA log for sunset2"):
        load_traverse("brisbane", "sunset2", root=tmp_path)
    with pytest.raises(FileNotFoundError, match="root folder not found"):
        load_traverse("brisbane", "sunset1", root=tmp_path / "nope")
    with pytest.raises(ValueError, match="unknown dataset"):
        load_traverse("oxford", "x", root=tmp_path)
    nmea = tmp_path / "sunset1.nmea"
    nmea.write_text(nmea.read_text().replace("*", "*0", 1))
    with pytest.raises(ValueError, match="line 1"):
        load_traverse("brisbane", "sunset1", root=tmp_path)


def test_brisbane_original_bag_release(tmp_path):
    from test_readers import write_bag

    from flash_jax.events import make_events

    write_brisbane(tmp_path)
    t = SYNC_SUNSET1_US + np.arange(0, 6_000_000, 250_000)
    ev = make_events(t, np.arange(len(t)) % 346, np.arange(len(t)) % 260, np.ones(len(t)))
    write_bag(tmp_path / "dvs_vpr_2020-04-21-17-03-03.bag", [ev[:10], ev[10:]])
    trav = load_traverse("brisbane", "dvs_vpr_2020-04-21-17-03-03", root=tmp_path, release="bag")
    np.testing.assert_array_equal(trav.events["t"], t[t <= SYNC_SUNSET1_US + 5_000_000])


# --------------------------------------------------------------------------
# QCR


def test_shipped_annotation_table_is_honest():
    table = read_annotations(ANNOTATIONS)
    assert set(table) == set(TRAVERSES) and len(TRAVERSES) == 16
    for name, ann in table.items():
        assert ann["place"].tolist() == list(range(11))
        np.testing.assert_array_equal(ann["percent"], np.arange(0, 101, 10))
        assert ann["status"] in ({"prior-code"}, {"missing"})
        assert (ann["time_us"] is None) == (ann["status"] == {"missing"}), name
    with_times = sorted(n for n, a in table.items() if a["time_us"] is not None)
    assert with_times == sorted(ANNOTATED) and len(ANNOTATED) == 7
    # spot checks against the prior code's gt_times / first_times (by hand)
    assert table["bags_2021-08-19-08-25-42"]["time_us"][-1] == 163_000_000
    assert table["bags_2021-08-19-08-25-42"]["offset_us"] == 2_000_000
    assert table["bags_2021-08-20-10-19-45"]["time_us"][3] == 12_700_000
    assert table["bags_2021-08-20-10-19-45"]["offset_us"] == 0
    assert table["bags_2021-08-19-09-45-28"]["time_us"][6] == 102_500_000
    header = ANNOTATIONS.read_text()
    assert "Tobias-Fischer/sparse-event-vpr" in header
    assert "4d5dd360f2e5fd8db808af0e8ee7227e3b6b6502" in header
    # the default place percents: time fractions averaged over the 7 traverses
    got = place_percents(table, "bags_2022-03-28-11-51-26")
    want = [0, 4.25, 8.64, 20.07, 36.71, 48.83, 63.90, 77.53, 91.74, 96.45, 100]
    np.testing.assert_allclose(got, want, atol=0.006)
    assert np.array_equal(got, place_percents(table, "bags_2021-08-20-10-19-45"))


def test_place_percent_choices_by_hand(tmp_path):
    rows = ["traverse,place,percent,time_s,offset_s,status"]
    for name, times in (("a", [0, 1, 3]), ("b", [10, 12, 14]), ("c", ["", "", ""])):
        rows += [f"{name},{k},{50 * k},{t},0,x" for k, t in enumerate(times)]
    path = tmp_path / "t.csv"
    path.write_text("\n".join(rows) + "\n")
    table = read_annotations(path)
    # a: fractions 0, 1/3, 1; b: 0, 1/2, 1 -> mean 0, 5/12, 1 (c has no times)
    np.testing.assert_allclose(place_percents(table, "a"), [0, 100 * 5 / 12, 100])
    np.testing.assert_allclose(
        place_percents(table, "a", place_percent="time-fraction"), [0, 100 / 3, 100]
    )
    np.testing.assert_array_equal(place_percents(table, "b", place_percent="table"), [0, 50, 100])
    with pytest.raises(ValueError, match="place_percent must be one of"):
        place_percents(table, "a", place_percent="even")
    with pytest.raises(ValueError, match="place times missing"):
        place_percents(table, "c")


def write_table(path, name, times_s, offset_s="2.5"):
    rows = ["# my annotations", "traverse,place,percent,time_s,offset_s,status"]
    for k, t in enumerate(times_s):
        rows.append(f"{name},{k},{10 * k},{t},{offset_s},measured")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_qcr_user_annotations_give_percent_progress(tmp_path):
    name = "bags_2021-08-19-08-25-42"
    t0 = 1_629_325_544_892_744
    t = t0 + np.arange(0, 40_000_000, 50_000)
    write_events(tmp_path / f"{name}_denoised.parquet", t)
    times = [0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30.5]
    table = write_table(tmp_path / "mine.csv", name, times)
    trav = load_traverse("qcr", "2021-08-19-08-25-42", root=tmp_path, annotations=table)
    assert trav.positions.kind == "percent"
    expected = t0 + 2_500_000 + np.round(np.array(times) * 1e6).astype(np.int64)
    np.testing.assert_array_equal(trav.positions.times_us, expected.astype(float))
    # halfway between place 3 (9 s) and place 4 (12 s): with the table's percents
    # (30, 40) 35 %; by default (mean time fraction of the one traverse) 10.5 / 30.5
    assert trav.positions.at([t0 + 2_500_000 + 10_500_000])[0, 0] == pytest.approx(
        100 * 10.5 / 30.5
    )
    measured = load_traverse(
        "qcr", "2021-08-19-08-25-42", root=tmp_path, annotations=table, place_percent="table"
    )
    assert measured.positions.at([t0 + 2_500_000 + 10_500_000])[0, 0] == pytest.approx(35.0)
    assert trav.events["t"][0] >= expected[0] and trav.events["t"][-1] <= expected[-1]
    assert len(trav.events) == np.count_nonzero((t >= expected[0]) & (t <= expected[-1]))


def test_qcr_shipped_prior_code_rows_and_refused_placeholders(tmp_path):
    name = "bags_2022-03-28-12-01-42"
    t0 = 1_648_432_912_934_640
    write_events(tmp_path / f"{name}_denoised.parquet", t0 + np.arange(0, 80_000_000, 100_000))
    trav = load_traverse("qcr", name, root=tmp_path)
    assert trav.positions.times_us[0] == t0 + 7_700_000
    assert trav.positions.times_us[-1] == t0 + 7_700_000 + 64_500_000
    assert trav.metadata["annotation_status"] == ["prior-code"]
    assert trav.metadata["place_percent"] == "mean-fraction"
    assert trav.positions.values[1, 0] == pytest.approx(4.25, abs=0.006)
    even = load_traverse("qcr", name, root=tmp_path, place_percent="table")
    np.testing.assert_array_equal(even.positions.values[:, 0], np.arange(0, 101, 10))
    other = "bags_2021-10-21-10-32-55"
    write_events(tmp_path / f"{other}_denoised.parquet", t0 + np.arange(0, 10_000, 100))
    with pytest.raises(ValueError, match="no annotated times.*pass annotations="):
        load_traverse("qcr", other, root=tmp_path)


def test_qcr_errors(tmp_path):
    name = "bags_2021-08-19-08-25-42"
    write_events(tmp_path / f"{name}_denoised.parquet", np.arange(1000) * 1000)
    bad = write_table(tmp_path / "bad.csv", name, [0, 1, 2, 2, 4, 5, 6, 7, 8, 9, 10])
    with pytest.raises(ValueError, match="do not increase strictly"):
        load_traverse("qcr", name, root=tmp_path, annotations=bad)
    junk = write_table(tmp_path / "junk.csv", name, ["abc"] + list(range(1, 11)))
    with pytest.raises(ValueError, match="'abc' is not a number"):
        load_traverse("qcr", name, root=tmp_path, annotations=junk)
    nocol = tmp_path / "nocol.csv"
    nocol.write_text("traverse,place,time_s\nx,0,1\n")
    with pytest.raises(
        ValueError, match=r"missing column\(s\) \['percent', 'offset_s', 'status'\]"
    ):
        load_traverse("qcr", name, root=tmp_path, annotations=nocol)
    good = write_table(tmp_path / "good.csv", "bags_2099-01-01-00-00-00", range(11))
    with pytest.raises(ValueError, match="not in the annotation table"):
        load_traverse("qcr", name, root=tmp_path, annotations=good)
    with pytest.raises(FileNotFoundError, match="_denoised.parquet"):
        load_traverse("qcr", "bags_2099-01-01-00-00-00", root=tmp_path, annotations=good)


# --------------------------------------------------------------------------
# The documented QCR commands run (synthetic stand-ins of the parquets)

#: (reference, query) pairs named in README.md, experiments/README.md and the
#: docstrings of rac_ablation.py / ultra_short_windows.py / tcm_cdf.py.
DOCUMENTED_QCR_PAIRS = [
    ("bags_2022-03-28-11-51-26", "bags_2022-03-28-12-01-42"),
    ("bags_2021-08-19-08-25-42", "bags_2021-08-19-08-28-43"),
]


def _qcr_stand_ins(root):
    for name in {n for pair in DOCUMENTED_QCR_PAIRS for n in pair}:
        # 180 s of sparse random events (the annotated span is <= 165 s + offset)
        t = 1_600_000_000_000_000 + np.arange(0, 180_000_000, 2_000)
        write_events(root / f"{name}_denoised.parquet", t, seed=len(name))


@pytest.mark.slow
def test_documented_qcr_commands_run(tmp_path, capsys):
    import sys
    from pathlib import Path

    from flash_jax.cli import main

    _qcr_stand_ins(tmp_path)
    quick = ["--windows", "1s", "--methods", "flash,sad", "--max-queries", "10"]
    pairs = ",".join(f"{r}:{q}" for r, q in DOCUMENTED_QCR_PAIRS)
    argv = ["eval", "--dataset", "qcr", "--root", str(tmp_path), "--pairs", pairs]
    assert main([*argv, *quick, "--out", str(tmp_path / "p")]) == 0
    assert "mean over 2 pairs" in capsys.readouterr().out
    assert (tmp_path / "p" / "summary.csv").is_file()
    experiments = Path(__file__).resolve().parent.parent / "experiments"
    sys.path.insert(0, str(experiments))
    try:
        import rac_ablation
        import tcm_cdf
        import ultra_short_windows
    finally:
        sys.path.remove(str(experiments))
    ref, qry = DOCUMENTED_QCR_PAIRS[1]
    data = ["--dataset", "qcr", "--root", str(tmp_path), "--reference", ref, "--query", qry]
    assert (
        rac_ablation.main(
            [*data, "--windows", "1s", "--max-queries", "10", "--out", str(tmp_path / "r")]
        )
        == 0
    )
    assert (
        ultra_short_windows.main(
            [*data, "--windows", "1s", "--max-queries", "10", "--out", str(tmp_path / "u")]
        )
        == 0
    )
    assert (
        tcm_cdf.main(
            [
                *data,
                "--window",
                "1s",
                "--methods",
                "flash",
                "--blocks",
                "2",
                "--block-size",
                "5",
                "--out",
                str(tmp_path / "t"),
            ]
        )
        == 0
    )


def test_eval_passes_qcr_and_brisbane_options(tmp_path, capsys, monkeypatch):
    import flash_jax.datasets as datasets
    from flash_jax.cli import main

    seen = []
    real = datasets.load_traverse

    def spy(dataset, name, **kw):
        seen.append((dataset, name, {k: v for k, v in kw.items() if k != "root"}))
        return real(dataset, name, **kw)

    monkeypatch.setattr(datasets, "load_traverse", spy)
    _qcr_stand_ins(tmp_path)
    ref, qry = DOCUMENTED_QCR_PAIRS[0]
    table = tmp_path / "mine.csv"
    rows = ["traverse,place,percent,time_s,offset_s,status"]
    for name in (ref, qry):
        rows += [f"{name},{k},{10 * k},{5 * k + 1},0,mine" for k in range(11)]
    table.write_text("\n".join(rows) + "\n")
    argv = [
        "eval",
        "--dataset",
        "qcr",
        "--root",
        str(tmp_path),
        "--reference",
        ref,
        "--query",
        qry,
        "--annotations",
        str(table),
        "--place-percent",
        "table",
        "--windows",
        "1s",
        "--methods",
        "sad",
        "--max-queries",
        "5",
        "--out",
        str(tmp_path / "o"),
    ]
    assert main(argv) == 0
    assert seen == [
        ("qcr", ref, {"place_percent": "table", "annotations": str(table)}),
        ("qcr", qry, {"place_percent": "table", "annotations": str(table)}),
    ]
    # Brisbane-only options on QCR: one line, exit 1; a bad --sync-start: usage error
    assert main([*argv[:-2], "--sync-start", "sunset1=1587452582.35", "--out", "x"]) == 1
    assert "Brisbane options" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--dataset", "brisbane", "--sync-start", "sunset1=abc"])
    seen.clear()
    write_brisbane(tmp_path)
    bris = [
        "eval",
        "--dataset",
        "brisbane",
        "--root",
        str(tmp_path),
        "--reference",
        "sunset1",
        "--query",
        "sunset1",
        "--sync-start",
        "sunset1=1587452593.35",
        "--windows",
        "1s",
        "--methods",
        "sad",
        "--max-queries",
        "3",
        "--out",
        str(tmp_path / "b"),
    ]
    main(bris)
    assert seen and seen[0] == (
        "brisbane",
        "sunset1",
        {"sync_table": "parquet", "sync_start_s": "1587452593.35"},
    )
