"""experiments/reader_fuzz.py on a few damaged files: it runs, counts, writes its table."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import reader_fuzz  # noqa: E402


def test_reader_fuzz_tiny(tmp_path):
    reader_fuzz.main(["--trials", "6", "--events", "200", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "reader_fuzz.json").read_text())
    formats = {r["format"] for r in data["rows"]}
    assert {"npy", "npz", "flash hdf5", "text", "raw_events hdf5", "metavision hdf5"} <= formats
    for r in data["rows"]:
        assert r["read"] + r["clear_error"] + r["hang"] + sum(r["other"].values()) == 6
        assert r["other"] == {} and r["hang"] == 0, r  # no traceback, no hang
    md = (tmp_path / "reader_fuzz.md").read_text()
    assert md.count("\n| ") == len(data["rows"]) + 1


def test_damage_is_one_of_the_three_kinds_and_deterministic():
    data = bytes(range(256)) * 4
    a = [reader_fuzz.damaged(data, k, np.random.default_rng(1)) for k in range(3)]
    b = [reader_fuzz.damaged(data, k, np.random.default_rng(1)) for k in range(3)]
    assert a == b
    flipped, cut, scribbled = a
    assert len(flipped) == len(data)
    assert 1 <= sum(x != y for x, y in zip(flipped, data, strict=True)) <= 3
    assert 1 <= len(cut) < len(data) and data.startswith(cut)
    assert len(scribbled) == len(data)
    assert sum(x != y for x, y in zip(scribbled, data, strict=True)) <= 32
