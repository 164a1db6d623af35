"""experiments/database_fuzz.py on a few damaged databases: runs, counts, no traceback or hang."""

from __future__ import annotations

import json
import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import database_fuzz  # noqa: E402


def test_database_fuzz_tiny(tmp_path):
    database_fuzz.main(["--trials", "3", "--frames", "40", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "database_fuzz.json").read_text())
    targets = {(r["layout"], r["target"]) for r in data["rows"]}
    for layout in ("checksummed", "before checksums"):
        for name in ("packed", "popcounts", "times_us", "positions"):
            assert (layout, f"data {name}") in targets
        for name in ("format", "n_frames", "meta_source", "kind", "times_us"):
            assert (layout, f"header {name}") in targets
    assert ("before checksums", "global heap") in targets  # variable-length strings
    assert ("checksummed", "global heap") not in targets  # strings stored inline
    for r in data["rows"]:
        assert (
            r["same"] + r["different"] + r["clear_error"] + r["hang"] + sum(r["other"].values())
            == 3
        )
        assert r["other"] == {} and r["hang"] == 0, r  # no traceback, no hang
        if r["layout"] == "checksummed":
            assert r["different"] == 0, r  # never a silent wrong answer
    md = (tmp_path / "database_fuzz.md").read_text()
    assert md.count("\n| ") == len(data["rows"]) + 1


def test_damage_stays_inside_the_target():
    import numpy as np

    data = bytes(range(256)) * 8
    spans = [(100, 200), (1500, 1600)]
    for trial in range(30):
        rng = np.random.default_rng(trial)
        bad = database_fuzz.damaged(data, spans, trial, rng)
        if trial % 3 == 1:  # a truncation inside one span
            assert any(lo <= len(bad) < hi for lo, hi in spans) and data.startswith(bad)
        else:
            changed = [i for i in range(len(data)) if bad[i] != data[i]]
            assert len(bad) == len(data) and changed
            assert all(any(lo <= i < hi for lo, hi in spans) for i in changed)
