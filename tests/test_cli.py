"""Tests of the ``flash-vpr`` command line (flash_jax/cli.py).

Commands run in-process through :func:`flash_jax.cli.main` (importing jax in a
subprocess is slow); one subprocess proves the console script is installed.
The event file is built by hand: window ``i`` shows the pattern of place
``PLACES[i]`` (``None``: an empty window), so frames, statistics and the
expected matches are known without the code under test.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import shutil
import subprocess

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import flash_jax.evaluation as evaluation
from flash_jax import (
    EVENT_DTYPE,
    ReferenceDatabase,
    flash_match,
    load_traverse,
    make_events,
    packed_frames,
    save_events,
)
from flash_jax.cli import main

SENSOR = (32, 16)  # 2x2 sensor pixels per frame pixel
FRAME = (16, 8)
W = 250  # us
T0 = 1000  # first event: windows start here, not at 0
# place 5 twice (window 2 is a copy of window 0), an empty window, place 9 twice
PLACES = [5, 9, 5, None, 12, 9, 30]
COMMANDS = ("demo", "index", "query", "eval", "stats", "bench")


def _cells(place):
    return np.random.default_rng(place).choice(FRAME[0] * FRAME[1], size=10, replace=False)


def _events():
    out = []
    for i, place in enumerate(PLACES):
        t0 = T0 + i * W
        if place is None:
            continue
        cells = _cells(place)
        for k, c in enumerate(cells):
            out.append((t0 + 20 * k, 2 * (c % FRAME[0]), 2 * (c // FRAME[0]) + 1, k % 2))
    # one event in the last microsecond, so the last window is complete
    c = _cells(PLACES[-1])[0]
    out.append((T0 + len(PLACES) * W - 1, 2 * (c % FRAME[0]) + 1, 2 * (c // FRAME[0]), 1))
    ev = np.array(out, dtype=EVENT_DTYPE)
    return ev[np.argsort(ev["t"], kind="stable")]


EVENTS = _events()


@pytest.fixture
def events_file(tmp_path):
    path = tmp_path / "events.h5"
    save_events(path, EVENTS, sensor_size=SENSOR)
    return path


def _one_line_error(capsys, rc, *needles):
    err = capsys.readouterr().err
    assert rc == 1
    # the error is one line; eval's progress bar (tqdm, on stderr) may precede it
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("evaluating:")]
    assert len(lines) == 1, err
    assert lines[0].startswith("flash-vpr: error: ")
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0]
    return lines[0]


def _index(events_file, db):
    argv = ["index", str(events_file), "--window", "0.25ms", "--frame-size", "16x8"]
    return main([*argv, "--out", str(db)])


# --------------------------------------------------------------------------- index + query


@pytest.mark.parametrize("layout", ["dense", "transposed", "auto"])
@pytest.mark.parametrize("rac", [True, False], ids=["rac", "no-rac"])
def test_index_query_round_trip(tmp_path, events_file, capsys, rac, layout):
    db, matches = tmp_path / "db.h5", tmp_path / "matches.csv"
    assert _index(events_file, db) == 0
    assert "7 reference frames" in capsys.readouterr().out
    argv = ["query", str(db), str(events_file), "--out", str(matches), "--layout", layout]
    assert main(argv + ([] if rac else ["--no-rac"])) == 0
    assert str(matches) in capsys.readouterr().out
    with open(matches, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(PLACES)  # one row per query window
    assert list(rows[0]) == ["query", "t_start_us", "match", "score", "ref_t_start_us"]
    starts = [T0 + W * i for i in range(len(PLACES))]
    assert [int(r["query"]) for r in rows] == list(range(len(PLACES)))
    assert [float(r["t_start_us"]) for r in rows] == starts
    match = np.array([int(r["match"]) for r in rows])
    assert [float(r["ref_t_start_us"]) for r in rows] == [starts[m] for m in match]
    # against the kernel called directly on the same frames
    frames, _ = packed_frames(EVENTS, W, sensor_size=SENSOR, frame_size=FRAME)
    idx, score = flash_match(frames, frames, rac=rac)
    np.testing.assert_array_equal(match, np.asarray(idx))
    np.testing.assert_allclose([float(r["score"]) for r in rows], np.asarray(score), rtol=1e-5)
    if rac:
        # a query identical to a reference finds itself, or an identical earlier window
        # (ties -> lowest index); the empty window ties everywhere -> 0
        first_of_place = {}
        expect = [
            first_of_place.setdefault(p, i) if p is not None else 0 for i, p in enumerate(PLACES)
        ]
        assert match.tolist() == expect == [0, 1, 0, 0, 4, 1, 6]


def test_index_refuses_a_too_short_recording(tmp_path, events_file, capsys):
    db = tmp_path / "db.h5"
    argv = ["index", str(events_file), "--window", "1s", "--frame-size", "16x8", "--out", str(db)]
    _one_line_error(capsys, main(argv), "no complete")
    assert not db.exists()


# --------------------------------------------------------------------------- stats


def test_stats_prints_the_table_and_writes_out(tmp_path, events_file, capsys):
    out = tmp_path / "stats.json"
    argv = ["stats", str(events_file), "--windows", "0.25ms,500us", "--frame-size", "16x8"]
    assert main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| window ms |" in printed and str(out) in printed
    # independent: active frame pixels per window from the place patterns
    active = [set(_cells(p)) if p is not None else set() for p in PLACES]
    active[-1] |= {_cells(PLACES[-1])[0]}
    per_event = [10 if p is not None else 0 for p in PLACES]
    per_event[-1] += 1
    mean_250 = sum(map(len, active)) / 7
    pairs = [active[0] | active[1], active[2] | active[3], active[4] | active[5]]  # 3 of 500 us
    mean_500 = sum(map(len, pairs)) / 3
    assert f"| 0.25 | {sum(per_event) / 7:.2f} | {mean_250:.2f} |" in printed
    assert f"| 0.5 | {sum(per_event[:6]) / 3:.2f} | {mean_500:.2f} |" in printed
    rows = json.loads(out.read_text())
    assert [(r["window_us"], r["n_windows"], r["n_events"]) for r in rows] == [
        (250.0, 7, sum(per_event)),
        (500.0, 3, sum(per_event[:6])),
    ]
    assert rows[0]["mean_active_pixels"] == mean_250
    assert rows[1]["mean_active_pixels"] == mean_500


@pytest.mark.parametrize("suffix", [".json", ".csv"])
def test_stats_says_no_complete_window_fits_a_window_longer_than_the_stream(
    tmp_path, events_file, capsys, suffix
):
    out = tmp_path / f"stats{suffix}"
    argv = ["stats", str(events_file), "--windows", "0.25ms,1e30us", "--frame-size", "16x8"]
    assert main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    span = len(PLACES) * W  # the stream covers [T0, T0 + 7 * 250) us
    assert f"| 1e+27 | no complete window fits in the stream's {span:,} us | - | - |" in printed
    assert f"| 0.25 | {(10 * 6 + 1) / 7:.2f} |" in printed  # the other window is unaffected
    assert "nan" not in printed.lower()
    text = out.read_text()
    assert "nan" not in text.lower()
    if suffix == ".json":
        long = json.loads(text)[1]
        assert long["window_us"] == 1e30 and long["n_windows"] == 0 and long["n_events"] == 0
        assert long["span_us"] == span
        assert long["mean_events"] is None and long["mean_active_pixels"] is None
        assert long["active_fraction"] is None
    else:
        with open(out, newline="") as f:
            long = list(csv.DictReader(f))[1]
        assert long["n_windows"] == "0" and long["mean_events"] == ""


@pytest.mark.parametrize(
    "argv, window",
    [
        (["stats", "EVENTS", "--windows", "0.25ms,1e-400us"], "1e-400us"),
        (["stats", "EVENTS", "--windows", "1e400us"], "1e400us"),
        (["stats", "EVENTS", "--windows", "nan ms"], "nan ms"),
        (["stats", "EVENTS", "--windows", "0us"], "0us"),
        (["stats", "EVENTS", "--windows=-3us"], "-3us"),
        (["index", "EVENTS", "--window", "1e999999999us", "--out", "DB"], "1e999999999us"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_absurd_windows_are_usage_errors_naming_the_window(
    tmp_path, events_file, capsys, argv, window
):
    argv = [a.replace("EVENTS", str(events_file)).replace("DB", str(tmp_path / "db")) for a in argv]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "Overflow" not in err
    assert f"'{window}'" in err.strip().splitlines()[-1]


# --------------------------------------------------------------------------- eval


@pytest.fixture(scope="module")
def sim_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sim-cache")


def test_eval_on_synthetic_writes_table_and_plots(tmp_path, sim_cache, capsys, monkeypatch):
    # 16x8 frames instead of 86x65: the same code path, a much cheaper kernel compile
    monkeypatch.setitem(evaluation.evaluate.__kwdefaults__, "frame_size", FRAME)
    out = tmp_path / "out"
    argv = [
        "eval",
        "--duration",
        "1",
        "--margin",
        "0",
        "--windows",
        "5ms",
        "--methods",
        "flash,sad",
    ]
    argv += ["--blocks", "2", "--block-size", "3", "--cache", str(sim_cache), "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    table = [line.split() for line in printed.splitlines() if line.startswith(("flash ", "sad "))]
    assert [t[0] for t in table] == ["flash", "sad"]
    assert sorted(os.listdir(out)) == [
        "pr_curves.png",
        "recall_vs_window.png",
        "results.csv",
        "results.json",
        "similarity.png",
        "tcm_cdf.png",
    ]
    for png in ("recall_vs_window.png", "tcm_cdf.png", "pr_curves.png", "similarity.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
    rows = json.loads((out / "results.json").read_text())
    with open(out / "results.csv", newline="") as f:
        csv_rows = list(csv.DictReader(f))
    ref = load_traverse("synthetic", "indoor-ref", root=sim_cache, duration_s=1.0)
    t = ref.events["t"]
    n_ref = (int(t[-1]) + 1 - int(t[0])) // 5000  # complete 5 ms windows
    assert [r["method"] for r in rows] == [r["method"] for r in csv_rows] == ["flash", "sad"]
    for r, c in zip(rows, csv_rows, strict=True):
        assert r["window_ms"] == 5.0 and r["n_query"] == 6 and r["n_ref"] == n_ref
        assert r["query_subset"] == "2 runs of 3 consecutive windows, every window"
        assert 0 <= r["recall@1"] <= r["recall@5"] <= 1
        assert float(c["recall@1"]) == r["recall@1"] and int(c["n_ref"]) == r["n_ref"]
        # the printed table shows the same recall@1
        printed_row = next(t for t in table if t[0] == r["method"])
        assert float(printed_row[2]) == pytest.approx(r["recall@1"], abs=5e-4)


def test_demo_shows_flash_at_sub_ms_windows(tmp_path, sim_cache, capsys, monkeypatch):
    # the headline: Flash with and without RAC at 0.125, 0.25 and 0.5 ms; the count
    # baselines only from 1 ms (their count frames would not fit at sub-ms on a 60 s pair)
    monkeypatch.setitem(evaluation.evaluate.__kwdefaults__, "frame_size", FRAME)
    out = tmp_path / "demo"
    argv = ["demo", "--quick", "--duration", "1", "--margin", "0", "--blocks", "2"]
    argv += ["--block-size", "3", "--cache", str(sim_cache), "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    rows = json.loads((out / "results.json").read_text())
    got = [(r["method"], r["window_ms"]) for r in rows]
    sub_ms = [(m, w) for w in (0.125, 0.25, 0.5) for m in ("flash", "flash-norac")]
    rest = [(m, w) for w in (1.0, 2.0) for m in ("flash", "flash-norac", "zoom", "sad")]
    assert got == sub_ms + rest  # ordered by window, the methods in their order
    ref = load_traverse("synthetic", "indoor-ref", root=sim_cache, duration_s=1.0)
    span = int(ref.events["t"][-1]) + 1 - int(ref.events["t"][0])
    for r in rows:
        assert np.isfinite(r["recall@1"]) and 0 <= r["recall@1"] <= r["recall@5"] <= 1
        assert r["n_query"] == 6 and r["n_ref"] == span // round(r["window_us"])
    # the printed table has the same rows, and says why the baselines start at 1 ms
    table = [line.split() for line in printed.splitlines() if line.startswith(("flash", "zoom"))]
    assert [(t[0], float(t[1])) for t in table] == [g for g in got if g[0] != "sad"]
    assert "the count baselines start at 1 ms" in printed
    for png in ("recall_vs_window.png", "tcm_cdf.png", "pr_curves.png", "similarity.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_failure_writes_nothing(tmp_path, sim_cache, capsys):
    out = tmp_path / "out"
    argv = ["eval", "--dataset", "qcr", "--out", str(out)]
    _one_line_error(capsys, main(argv), "--root")
    argv = ["eval", "--duration", "1", "--windows", "2s", "--methods", "sad"]
    argv += ["--cache", str(sim_cache), "--out", str(out)]
    _one_line_error(capsys, main(argv), "no complete")
    assert not out.exists()


# --------------------------------------------------------------------------- errors


def test_missing_file_is_one_line(tmp_path, capsys):
    missing = tmp_path / "nope.h5"
    rc = main(["index", str(missing), "--window", "1ms", "--out", str(tmp_path / "db.h5")])
    _one_line_error(capsys, rc, "nope.h5")
    rc = main(["query", str(missing), str(missing), "--out", str(tmp_path / "m.csv")])
    _one_line_error(capsys, rc, "nope.h5")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_database_is_one_line(tmp_path, events_file, capsys, damage):
    db = tmp_path / "db.h5"
    assert _index(events_file, db) == 0
    data = db.read_bytes()
    db.write_bytes(b"not a database at all" * 10 if damage == "garbage" else data[: len(data) // 2])
    capsys.readouterr()
    matches = tmp_path / "matches.csv"
    rc = main(["query", str(db), str(events_file), "--out", str(matches)])
    _one_line_error(capsys, rc, "db.h5")
    assert sorted(os.listdir(tmp_path)) == ["db.h5", "events.h5"]


@pytest.mark.parametrize(
    "argv",
    [
        pytest.param(["stats", "EVENTS", "--windows", "5parsecs"], id="stats-unit"),
        pytest.param(["stats", "EVENTS", "--windows", ","], id="stats-empty"),
        pytest.param(["eval", "--windows=-1ms"], id="eval-negative"),
        pytest.param(["index", "EVENTS", "--window", "bogus", "--out", "DB"], id="index-window"),
        pytest.param(["eval", "--methods", "flash,nope"], id="eval-method"),
        pytest.param(["index", "EVENTS", "--window", "1ms"], id="index-no-out"),
    ],
)
def test_usage_errors_exit_2(tmp_path, events_file, capsys, argv):
    argv = [a.replace("EVENTS", str(events_file)).replace("DB", str(tmp_path / "db")) for a in argv]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: flash-vpr" in err and "Traceback" not in err
    assert sorted(os.listdir(tmp_path)) == ["events.h5"]


def test_debug_reraises(tmp_path):
    missing = str(tmp_path / "nope.h5")
    with pytest.raises(FileNotFoundError):
        main(["--debug", "index", missing, "--window", "1ms", "--out", str(tmp_path / "db")])
    with pytest.raises(FileNotFoundError):
        main(["index", missing, "--window", "1ms", "--out", str(tmp_path / "db"), "--debug"])


def test_query_to_a_missing_folder_leaves_nothing(tmp_path, events_file, capsys):
    db = tmp_path / "db.h5"
    assert _index(events_file, db) == 0
    before = sorted(os.listdir(tmp_path))
    rc = main(["query", str(db), str(events_file), "--out", str(tmp_path / "no" / "m.csv")])
    _one_line_error(capsys, rc, "does not exist")
    argv = ["index", str(events_file), "--window", "1ms", "--frame-size", "16x8"]
    rc = main([*argv, "--out", str(tmp_path / "no" / "db.h5")])
    _one_line_error(capsys, rc, "does not exist")
    assert sorted(os.listdir(tmp_path)) == before


def test_query_keeps_a_previous_output_on_failure(tmp_path, events_file, capsys):
    db, matches = tmp_path / "db.h5", tmp_path / "matches.csv"
    assert _index(events_file, db) == 0
    matches.write_text("previous\n")
    other = tmp_path / "other.h5"
    save_events(other, EVENTS, sensor_size=(64, 16))  # another sensor: refused
    rc = main(["query", str(db), str(other), "--out", str(matches)])
    _one_line_error(capsys, rc, "sensor")
    assert matches.read_text() == "previous\n"
    assert sorted(os.listdir(tmp_path)) == ["db.h5", "events.h5", "matches.csv", "other.h5"]


# --------------------------------------------------------------------------- help


@pytest.mark.parametrize("command", COMMANDS)
def test_subcommand_help_has_an_example(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert f"usage: flash-vpr {command}" in out
    assert "Example:" in out and f"flash-vpr {command}" in out.split("Example:")[1]


def test_console_script_help():
    exe = shutil.which("flash-vpr")
    if exe is None:
        pytest.skip("flash-vpr is not installed (pip install -e . --no-deps)")
    proc = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Example: flash-vpr demo" in proc.stdout
    for command in COMMANDS:
        assert command in proc.stdout


# --------------------------------------------------------------------------- robustness (issue 15)


def _text_events(path, events=EVENTS):
    # UZH layout, t in seconds, no sensor size declared
    path.write_text("".join(f"{t / 1e6:.6f} {x} {y} {p}\n" for t, x, y, p in events.tolist()))
    return path


def test_query_sensor_size_reaches_the_framing(tmp_path, events_file, capsys):
    # a 32x16 database queried with events declared to come from a 64x32 sensor: refused
    # (it used to frame them on the database's 32x16 grid and exit 0)
    db, matches = tmp_path / "db.h5", tmp_path / "m.csv"
    assert _index(events_file, db) == 0
    txt = _text_events(tmp_path / "ev.txt")
    capsys.readouterr()
    rc = main(["query", str(db), str(txt), "--out", str(matches), "--sensor-size", "64x32"])
    _one_line_error(capsys, rc, "64x32", "32x16")
    assert not matches.exists()
    # the same events with the database's sensor (given or defaulted) are matched
    for extra in (["--sensor-size", "32x16"], []):
        assert main(["query", str(db), str(txt), "--out", str(matches), *extra]) == 0
        assert matches.read_text().count("\n") == len(PLACES) + 1


def test_query_events_from_a_file_declaring_another_sensor_are_refused(
    tmp_path, events_file, capsys
):
    db, matches = tmp_path / "db.h5", tmp_path / "m.csv"
    assert _index(events_file, db) == 0
    wide = tmp_path / "wide.h5"
    save_events(wide, EVENTS, sensor_size=(64, 32))  # every event inside 32x16 too
    capsys.readouterr()
    rc = main(["query", str(db), str(wide), "--out", str(matches), "--sensor-size", "64x32"])
    _one_line_error(capsys, rc, "64x32")
    assert not matches.exists()


@pytest.mark.parametrize("command", ["index", "stats"])
@pytest.mark.parametrize("frame", ["1x99999", "33x8", "16x17"])
def test_every_command_refuses_a_frame_larger_than_the_sensor(
    tmp_path, events_file, capsys, command, frame
):
    out = tmp_path / "out.json"
    if command == "index":
        argv = ["index", str(events_file), "--window", "0.25ms", "--out", str(out)]
    else:
        argv = ["stats", str(events_file), "--windows", "0.25ms", "--out", str(out)]
    _one_line_error(capsys, main([*argv, "--frame-size", frame]), "larger than the sensor")
    assert not out.exists()
    # with --sensor-size the check happens before the file is read
    missing = tmp_path / "missing.h5"
    argv = [a.replace(str(events_file), str(missing)) for a in argv]
    rc = main([*argv, "--frame-size", frame, "--sensor-size", "32x16"])
    _one_line_error(capsys, rc, "larger than the sensor")


def test_index_refuses_too_many_windows_with_the_numbers(tmp_path, capsys):
    # two events 1 s apart at 1 ns windows: 10^9 windows (~700 GB); refused at once
    ev = make_events([0, 1_000_000], [0, 1], [0, 1], [1, 0], sensor_size=SENSOR)
    span = tmp_path / "span.h5"
    save_events(span, ev, sensor_size=SENSOR)
    db = tmp_path / "db.h5"
    db.write_bytes(b"previous")
    rc = main(["index", str(span), "--window", "1ns", "--frame-size", "16x8", "--out", str(db)])
    line = _one_line_error(capsys, rc, "1,000,001,000 windows", "limit", "longer window")
    assert "FLASH_JAX_MAX_BYTES" in line
    assert db.read_bytes() == b"previous"
    # a window longer than the recording: one line, not an OverflowError
    rc = main(["index", str(span), "--window", "1e30us", "--frame-size", "16x8", "--out", str(db)])
    _one_line_error(capsys, rc, "no complete")
    assert sorted(os.listdir(tmp_path)) == ["db.h5", "span.h5"]


def _bad_out_paths(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    folder = tmp_path / "folder"
    folder.mkdir()
    return {
        "empty": ("", "empty"),
        "folder": (str(folder), "folder"),
        "missing-folder": (str(tmp_path / "no" / "out"), "does not exist"),
        "under-a-file": (str(afile / "out"), "does not exist"),
    }


@pytest.mark.parametrize("case", ["empty", "folder", "missing-folder", "under-a-file"])
@pytest.mark.parametrize("command", ["index", "query", "stats"])
def test_bad_output_paths_are_refused_before_any_work(
    tmp_path, events_file, capsys, command, case, monkeypatch
):
    db = tmp_path / "db.h5"
    assert _index(events_file, db) == 0
    capsys.readouterr()
    out, needle = _bad_out_paths(tmp_path)[case]
    # the work itself would fail loudly if it started: the path check comes first
    import flash_jax.cli as cli

    def no_work(*args, **kwargs):
        raise AssertionError("work started before the output path was checked")

    monkeypatch.setattr(cli, "_load", no_work)
    monkeypatch.setattr(ReferenceDatabase, "load", no_work)
    argv = {
        "index": ["index", str(events_file), "--window", "0.25ms", "--frame-size", "16x8"],
        "query": ["query", str(db), str(events_file)],
        "stats": ["stats", str(events_file), "--frame-size", "16x8"],
    }[command]
    before = sorted(os.listdir(tmp_path))
    _one_line_error(capsys, main([*argv, "--out", out]), needle)
    assert sorted(os.listdir(tmp_path)) == before


@pytest.mark.parametrize("command", ["localize", "eval", "demo"])
def test_bad_output_paths_of_localize_eval_demo_are_refused_before_any_work(
    tmp_path, events_file, capsys, command, monkeypatch
):
    db = tmp_path / "db.h5"
    assert _index(events_file, db) == 0
    capsys.readouterr()
    afile = tmp_path / "afile"
    afile.write_text("x")
    import flash_jax.cli as cli

    def no_work(*args, **kwargs):
        raise AssertionError("work started before the output path was checked")

    monkeypatch.setattr(ReferenceDatabase, "load", no_work)
    monkeypatch.setattr(cli, "_traverses", no_work)
    if command == "localize":
        argv, needle = (
            ["localize", str(db), str(events_file), "--out", str(afile / "e.csv")],
            ("does not exist"),
        )
    else:  # eval / demo write a folder of tables and figures
        argv, needle = [command, "--out", str(afile)], "is a file"
    before = sorted(os.listdir(tmp_path))
    _one_line_error(capsys, main(argv), needle)
    assert sorted(os.listdir(tmp_path)) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_an_unwritable_folder_is_refused(tmp_path, events_file, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        argv = ["index", str(events_file), "--window", "0.25ms", "--frame-size", "16x8"]
        _one_line_error(capsys, main([*argv, "--out", str(ro / "db.h5")]), "not writable")
    finally:
        ro.chmod(0o700)


@pytest.mark.parametrize("case", ["missing", "folder", "garbage"])
@pytest.mark.parametrize("which", ["events", "database"])
def test_missing_or_bad_inputs_are_one_line(tmp_path, events_file, capsys, case, which):
    db = tmp_path / "db.h5"
    assert _index(events_file, db) == 0
    capsys.readouterr()
    bad = {"missing": tmp_path / "nope.h5", "folder": tmp_path / "dir", "garbage": tmp_path / "g"}
    bad["folder"].mkdir()
    bad["garbage"].write_bytes(b"\x00garbage" * 20)
    path = bad[case]
    out = tmp_path / "out.csv"
    if which == "events":
        for argv in (
            ["index", str(path), "--window", "1ms", "--out", str(tmp_path / "new.h5")],
            ["query", str(db), str(path), "--out", str(out)],
            ["stats", str(path)],
        ):
            _one_line_error(capsys, main(argv), path.name)
    else:
        _one_line_error(
            capsys, main(["query", str(path), str(events_file), "--out", str(out)]), path.name
        )
    assert not out.exists() and not (tmp_path / "new.h5").exists()


@pytest.mark.parametrize(
    "argv",
    [
        pytest.param(
            ["index", "EVENTS", "--window", "1ms", "--frame-size", "0x5", "--out", "DB"],
            id="index-zero-frame",
        ),
        pytest.param(
            ["index", "EVENTS", "--window", "1ms", "--sensor-size", "-3x5", "--out", "DB"],
            id="index-negative-sensor",
        ),
        pytest.param(["index", "EVENTS", "--window", "0ms", "--out", "DB"], id="index-zero-window"),
        pytest.param(["index", "EVENTS", "--window", "nanms", "--out", "DB"], id="index-nan"),
        pytest.param(
            ["query", "DB", "EVENTS", "--out", "DB", "--layout", "bogus"], id="query-layout"
        ),
        pytest.param(
            ["query", "DB", "EVENTS", "--out", "DB", "--sensor-size", "abc"], id="query-sensor"
        ),
        pytest.param(["query", "DB", "EVENTS"], id="query-no-out"),
        pytest.param(["stats", "EVENTS", "--frame-size", "16x"], id="stats-frame"),
        pytest.param(["stats", "EVENTS", "--windows", "1ms,-2ms"], id="stats-negative"),
        pytest.param(["bench", "--sizes", "abc"], id="bench-sizes"),
        pytest.param(["bench", "--no-such-option"], id="bench-unknown"),
    ],
)
def test_bad_options_exit_2(tmp_path, events_file, capsys, argv):
    argv = [a.replace("EVENTS", str(events_file)).replace("DB", str(tmp_path / "db")) for a in argv]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage:" in err and "Traceback" not in err
    assert sorted(os.listdir(tmp_path)) == ["events.h5"]


@pytest.mark.parametrize("case", ["under-a-file", "file"])
def test_bench_refuses_a_bad_out_before_running(tmp_path, capsys, monkeypatch, case):
    import flash_jax.bench.cli as benchmark

    def no_run(*args, **kwargs):
        raise AssertionError("the study started before --out was checked")

    monkeypatch.setattr(benchmark, "main", no_run)
    afile = tmp_path / "afile"
    afile.write_text("x")
    out = afile / "sub" if case == "under-a-file" else afile
    _one_line_error(capsys, main(["bench", "--quick", "--out", str(out)]), "afile")


@pytest.mark.parametrize(
    "exc",
    [
        OverflowError("Python int too large to convert to C long"),
        MemoryError(),
        MemoryError("Unable to allocate 104. GiB for an array"),
        ZeroDivisionError("division by zero"),
        TypeError("bad\ntwo lines"),
        RuntimeError("an internal bug"),
        KeyError("packed"),
    ],
    ids=lambda e: type(e).__name__ + str(len(str(e))),
)
@pytest.mark.parametrize("command", ["index", "query", "stats"])
def test_every_exception_class_is_one_line(
    tmp_path, events_file, capsys, monkeypatch, exc, command
):
    import flash_jax.cli as cli

    db = tmp_path / "db.h5"
    assert _index(events_file, db) == 0
    capsys.readouterr()

    def boom(*args, **kwargs):
        raise exc

    monkeypatch.setattr(cli, "_load", boom)
    out = tmp_path / "out.csv"
    argv = {
        "index": ["index", str(events_file), "--window", "1ms", "--out", str(out)],
        "query": ["query", str(db), str(events_file), "--out", str(out)],
        "stats": ["stats", str(events_file)],
    }[command]
    line = _one_line_error(capsys, main(argv))
    if isinstance(exc, MemoryError):
        assert "out of memory" in line
    if isinstance(exc, RuntimeError | KeyError):
        assert type(exc).__name__ in line and "--debug" in line
    with pytest.raises(type(exc)):
        main(["--debug", *argv])


def test_bench_options_reach_the_benchmark(tmp_path, monkeypatch):
    # `flash-vpr bench --quick` used to be a usage error: argparse's REMAINDER dropped options
    import flash_jax.bench.cli as benchmark

    seen = []
    monkeypatch.setattr(benchmark, "main", lambda argv: seen.append(list(argv)) or 0)
    argv = ["--quick", "--out", str(tmp_path / "b"), "--sizes", "10"]
    assert main(["bench", *argv]) == 0
    assert main(["--debug", "bench", *argv]) == 0
    assert seen == [argv, argv]


# --------------------------------------------------------------------------- fuzz


@pytest.fixture(scope="module")
def fuzz_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    events = folder / "events.h5"
    save_events(events, EVENTS, sensor_size=SENSOR)
    assert _index(events, folder / "db.h5") == 0
    _text_events(folder / "ev.txt")
    return folder


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(w=st.integers(1, 80), h=st.integers(1, 40))
def test_query_sensor_size_is_used_or_refused(fuzz_files, w, h):
    # property: the CLI matches only when --sensor-size is the database's; otherwise one line
    out = fuzz_files / "m.csv"
    out.unlink(missing_ok=True)
    argv = ["query", str(fuzz_files / "db.h5"), str(fuzz_files / "ev.txt"), "--out", str(out)]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main([*argv, "--sensor-size", f"{w}x{h}"])
    if (w, h) == SENSOR:
        assert rc == 0 and out.exists()
    else:
        assert rc == 1 and not out.exists()
        assert err.getvalue().count("\n") == 1 and err.getvalue().startswith("flash-vpr: error:")


_SIZE_TEXT = st.one_of(
    st.tuples(st.integers(-2, 70), st.integers(-2, 40)).map(lambda s: f"{s[0]}x{s[1]}"),
    st.text("0123456789x.-e", max_size=6),
)
_WINDOW_TEXT = st.one_of(
    st.tuples(
        st.sampled_from(["0", "1", "1e30", "1e-9", "0.5", "250", "nan", "-3", "1e400"]),
        st.sampled_from(["", "ns", "us", "ms", "s", "parsec"]),
    ).map("".join),
    st.text("0123456789.eEnmus-", max_size=7),
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    command=st.sampled_from(["index", "stats"]),
    window=_WINDOW_TEXT,
    frame=_SIZE_TEXT,
    sensor=st.one_of(st.none(), _SIZE_TEXT),
)
def test_any_options_give_a_result_or_one_line(fuzz_files, command, window, frame, sensor):
    # whatever the option values: exit 0, a one-line error (1) or a usage error (2); no traceback
    out = fuzz_files / ("fuzz.h5" if command == "index" else "fuzz.json")
    argv = [command, str(fuzz_files / "events.h5"), "--frame-size", frame, "--out", str(out)]
    argv += ["--window" if command == "index" else "--windows", window]
    if sensor is not None:
        argv += ["--sensor-size", sensor]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code
    text = err.getvalue()
    assert "Traceback" not in text
    assert rc in (0, 1, 2), (rc, text)
    if rc == 1:
        assert text.count("\n") == 1 and text.startswith("flash-vpr: error:"), text
        assert "internal error" not in text, text
