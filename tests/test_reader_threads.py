"""experiments/reader_threads.py on a small stream: it runs and writes its table."""

from __future__ import annotations

import json
import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import reader_speed  # noqa: E402
import reader_threads  # noqa: E402


def test_reader_threads_tiny(tmp_path):
    reader_threads.main(["--events", "300000", "--repeats", "1", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "reader_threads.json").read_text())
    steps = [r["step"] for r in data["rows"]]
    assert sum(s.startswith("pack columns") for s in steps) == 4
    for r in data["rows"]:
        times = [v for v in (r["one_thread_ms"], r["two_threads_ms"]) if v is not None]
        assert times and all(v > 0 for v in times), r
    md = (tmp_path / "reader_threads.md").read_text()
    assert md.count("\n| ") == len(data["rows"]) + 1


def test_pack_writes_the_columns_into_records_exactly():
    import numpy as np

    from flash_jax.events import EVENT_DTYPE

    rng = np.random.default_rng(0)
    n = 1000
    cols = (
        rng.integers(-(2**40), 2**40, n),
        rng.integers(0, 346, n).astype(np.uint16),
        rng.integers(0, 260, n).astype(np.uint16),
        rng.integers(0, 2, n).astype(np.int8),
    )
    ev = np.zeros(n, EVENT_DTYPE)
    reader_speed.pack_into(ev, cols, 0, n, 64)
    for name, col in zip("txyp", cols, strict=True):
        assert ev[name].tolist() == col.tolist()
