"""Tests of the ``flash-vpr`` command line (flash_jax/cli.py).

Commands run in-process through :func:`flash_jax.cli.main` (importing jax in a
subprocess is slow); one subprocess proves the console script is installed.
The event file is built by hand: window ``i`` shows the pattern of place
``PLACES[i]`` (``None``: an empty window), so frames, statistics and the
expected matches are known without the code under test.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess

import numpy as np
import pytest

import flash_jax.evaluation as evaluation
from flash_jax import EVENT_DTYPE, flash_match, load_traverse, packed_frames, save_events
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
