"""experiments/reader_speed.py on tiny files: it runs, checks exactness, writes its table."""

from __future__ import annotations

import json
import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import reader_speed  # noqa: E402


def test_reader_speed_tiny(tmp_path, capsys):
    reader_speed.main(["--events", "3000", "--repeats", "1", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "reader_speed.json").read_text())
    formats = {r["format"] for r in data["rows"]}
    assert {"flash hdf5", "dsec", "npy"} <= formats
    for r in data["rows"]:
        assert r["events"] == 3000 and r["ratio"] > 0 and r["load_events_Mev_s"] > 0
        if r["container_step"] is None:
            assert r["floor_ratio"] is None  # text: no bare step (t must still be parsed)
        else:
            assert r["floor_ratio"] >= 1  # decoder + a step of non-negative time
    md = (tmp_path / "reader_speed.md").read_text()
    assert md.count("\n| ") == len(data["rows"]) + 1  # header + one line per format
    assert "load average" in md and "at the start" in md and "| floor |" in md
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
