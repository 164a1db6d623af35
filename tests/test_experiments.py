"""The experiment scripts with tiny settings: outputs exist and numbers match the library.

Each script's ``main(argv)`` runs on 1 s synthetic traverses (simulated once
per session into a shared cache), one window and a few queries, writing into
``tmp_path``; its table must equal what calling :mod:`flash_jax` directly
gives for the same settings.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import flash_jax as fj

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import event_statistics  # noqa: E402
import qcr_place_percent  # noqa: E402
import rac_ablation  # noqa: E402
import recall_vs_window  # noqa: E402
import subsampling  # noqa: E402
import tcm_cdf  # noqa: E402
import ultra_short_windows  # noqa: E402

DURATION = 1.0
MARGIN = 0.2  # seconds left out at each end of the query traverse
TOL = 0.5


@pytest.fixture(scope="session")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sim")


@pytest.fixture(scope="session")
def pair(cache):
    from flash_jax.simulator import synthetic_pair

    return synthetic_pair(preset="indoor", duration_s=DURATION, cache_dir=cache)


def _argv(cache, out, *extra):
    return ["--duration", str(DURATION), "--cache", str(cache), "--out", str(out), *extra]


def _subset(qry, **kw):
    return fj.QuerySubset(margin_s=MARGIN, **kw)


def _outputs(out: Path, *stems: str):
    for stem in stems:
        for ext in ("csv", "json"):
            assert (out / f"{stem}.{ext}").stat().st_size > 0, f"{stem}.{ext} missing"
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")], "temporary debris"


def _json(path):
    return json.loads(Path(path).read_text())


def _png(path):
    assert Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_recall_vs_window(cache, pair, tmp_path, capsys):
    argv = ["--windows", "1ms", "--methods", "flash,sad", "--max-queries", "20", "--top-n", "1"]
    assert recall_vs_window.main(_argv(cache, tmp_path, *argv, "--margin", str(MARGIN))) == 0
    assert str(tmp_path) in capsys.readouterr().out
    _outputs(tmp_path, "recall_vs_window", "summary")
    _png(tmp_path / "recall_vs_window.png")
    _png(tmp_path / "pr_curves.png")
    rows = _json(tmp_path / "recall_vs_window.json")
    ref, qry = pair
    direct = fj.evaluate(
        ref,
        qry,
        windows=["1ms"],
        methods=["flash", "sad"],
        tolerance=TOL,
        query_subset=_subset(qry, max_queries=20),
        top_n=1,
    )
    assert [r["method"] for r in rows] == ["flash", "sad"]
    for got, want in zip(rows, direct.rows, strict=True):
        for key in ("recall@1", "n_ref", "n_query", "query_subset"):
            assert got[key] == want[key], key
    summary = {r["method"]: r for r in _json(tmp_path / "summary.json")}
    assert summary["flash"]["best_baseline"] == "sad"
    assert summary["flash"]["ratio_vs_best_baseline"] == pytest.approx(
        rows[0]["recall@1"] / rows[1]["recall@1"]
    )


def test_rac_ablation(cache, pair, tmp_path):
    argv = ["--windows", "1ms", "--max-queries", "20", "--margin", str(MARGIN)]
    assert rac_ablation.main(_argv(cache, tmp_path, *argv)) == 0
    _outputs(tmp_path, "rac_ablation", "recall")
    _png(tmp_path / "rac_ablation.png")
    ref, qry = pair
    direct = fj.evaluate(
        ref,
        qry,
        windows=["1ms"],
        methods=["flash", "flash-norac", "zoom", "zoom-norac"],
        tolerance=TOL,
        query_subset=_subset(qry, max_queries=20),
        top_n=1,
    )
    r1 = {r["method"]: r["recall@1"] for r in direct.rows}
    table = _json(tmp_path / "rac_ablation.json")
    for rac, norac in rac_ablation.PAIRS:
        row = next(r for r in table if r["method"] == rac and r["scope"] == "1 ms")
        assert row["recall@1_rac"] == r1[rac] and row["recall@1_norac"] == r1[norac]
        if r1[norac]:
            assert row["ratio"] == pytest.approx(r1[rac] / r1[norac])
            assert row["gain"] == pytest.approx(row["ratio"] - 1)


def test_tcm_cdf(cache, pair, tmp_path):
    argv = ["--window", "1ms", "--methods", "flash,sad", "--blocks", "2", "--block-size", "10"]
    assert tcm_cdf.main(_argv(cache, tmp_path, *argv, "--margin", str(MARGIN))) == 0
    _outputs(tmp_path, "tcm_cdf")
    _png(tmp_path / "tcm_cdf.png")
    ref, qry = pair
    direct = fj.evaluate(
        ref,
        qry,
        windows=["1ms"],
        methods=["flash", "sad"],
        tolerance=TOL,
        query_subset=_subset(qry, blocks=2, block_size=10),
        top_n=1,
        lead_in_ms=5.0,
    )
    direct_seq = {m: direct.sequences[(m, 1000.0)] for m in ("flash", "sad")}
    rows = {r["method"]: r for r in _json(tmp_path / "tcm_cdf.json")}
    for want in direct.rows:
        got = rows[want["method"]]
        assert got["tcm_cdf@1ms"] == want["tcm_cdf@1ms"]
        assert got["recall@1"] == want["recall@1"]
        assert got["n_runs"] == 2
        # lead-in of 5 ms = 5 windows of 1 ms before the second run (the first starts at t_0)
        assert got["n_lead_in"] == 5
        # the 5 ms column, by brute force on the evaluated windows: correct and the
        # previous correct window within 5 windows (t_0 before the first)
        correct, positions, scored = direct_seq[want["method"]]
        hits = positions[correct]
        expect = 0
        for p, c, s_ in zip(positions, correct, scored, strict=True):
            before = hits[hits < p]
            prev = before[-1] if before.size else -1
            expect += bool(c and s_ and p - prev <= 5)
        assert got["tcm_cdf@5ms"] == expect / scored.sum()
    assert rows["flash"]["best_baseline"] == "sad"


def test_ultra_short_windows(cache, pair, tmp_path):
    argv = ["--windows", "125us", "--max-queries", "10", "--margin", str(MARGIN)]
    assert ultra_short_windows.main(_argv(cache, tmp_path, *argv)) == 0
    _outputs(tmp_path, "ultra_short_windows")
    _png(tmp_path / "ultra_short_windows.png")
    ref, qry = pair
    subset = _subset(qry, max_queries=10)
    direct = fj.evaluate(
        ref, qry, windows=["125us"], methods=["flash"], tolerance=TOL, query_subset=subset, top_n=1
    )
    (row,) = _json(tmp_path / "ultra_short_windows.json")
    assert row["recall@1"] == direct.rows[0]["recall@1"]
    # chance, by brute force: the mean fraction of references within the tolerance
    ref_t = fj.window_grid(ref.events["t"], 125).starts_us()
    q_t = fj.window_grid(qry.events["t"], 125).starts_us()
    assert len(ref_t) == row["n_ref"]
    sel, _, _ = subset.select(q_t)
    rp, qp = ref.positions.at(ref_t)[:, 0], qry.positions.at(q_t[sel])[:, 0]
    want = float((np.abs(qp[:, None] - rp[None, :]) <= TOL).mean())
    assert row["chance_recall@1"] == pytest.approx(want)


def test_subsampling(cache, pair, tmp_path):
    argv = ["--window", "1ms", "--factors", "1,2,4", "--max-queries", "20"]
    assert subsampling.main(_argv(cache, tmp_path, *argv, "--margin", str(MARGIN))) == 0
    _outputs(tmp_path, "subsampling", "summary")
    _png(tmp_path / "subsampling.png")
    rows = _json(tmp_path / "subsampling.json")
    assert [r["factor"] for r in rows] == [1, 2, 4]
    ref, qry = pair
    direct = fj.evaluate(
        ref,
        qry,
        windows=["1ms"],
        methods=["flash"],
        tolerance=TOL,
        query_subset=_subset(qry, max_queries=20),
        top_n=1,
    )
    assert rows[0]["recall@1"] == direct.rows[0]["recall@1"]  # factor 1 = the full database
    assert rows[0]["n_ref"] == direct.rows[0]["n_ref"]
    assert rows[1]["n_ref"] == -(-rows[0]["n_ref"] // 2)
    (summary,) = _json(tmp_path / "summary.json")
    assert summary["recall@1_full"] == rows[0]["recall@1"]
    # storage: packed frames of 86x65 = ceil(5590 / 32) = 175 uint32 words each
    for r in rows:
        assert r["storage_bytes"] == r["n_ref"] * 175 * 4
        assert r["storage_vs_full"] == r["n_ref"] / rows[0]["n_ref"]
        assert r["search_s"] > 0
    assert rows[0]["search_vs_full"] == 1.0
    # "Recall@1 lost": vs the full database and vs the previous factor
    for prev, r in zip(rows, rows[1:], strict=False):
        if rows[0]["recall@1"]:
            assert r["relative_drop_vs_full"] == pytest.approx(
                1 - r["recall@1"] / rows[0]["recall@1"]
            )
        if prev["recall@1"]:
            assert r["relative_drop"] == pytest.approx(1 - r["recall@1"] / prev["recall@1"])


def test_event_statistics(cache, pair, tmp_path):
    windows = ["62.5us", "1ms"]
    argv = ["--reference", "indoor-ref", "--windows", ",".join(windows)]
    assert event_statistics.main(_argv(cache, tmp_path, *argv)) == 0
    _outputs(tmp_path, "event_statistics")
    _png(tmp_path / "event_statistics.png")
    assert (tmp_path / "event_statistics.md").read_text().count("|") > 10
    ref, _ = pair
    want = fj.event_statistics(ref.events, windows, sensor_size=ref.sensor_size)
    rows = _json(tmp_path / "event_statistics.json")
    for got, w in zip(rows, want, strict=True):
        for key in ("n_windows", "mean_events", "mean_active_pixels"):
            assert got[key] == pytest.approx(w[key])
    assert rows[0]["paper_qcr_events"] == 14.16  # the paper's 0.0625 ms row


def test_event_statistics_of_a_file(pair, tmp_path):
    ref, _ = pair
    path = fj.save_events(tmp_path / "ev.h5", ref.events[:20000], sensor_size=ref.sensor_size)
    out = tmp_path / "out"
    assert (
        event_statistics.main(["--events", str(path), "--windows", "1ms", "--out", str(out)]) == 0
    )
    (row,) = _json(out / "event_statistics.json")
    (want,) = fj.event_statistics(ref.events[:20000], ["1ms"], sensor_size=ref.sensor_size)
    assert row["mean_events"] == pytest.approx(want["mean_events"])
    assert row["dataset"] == "ev.h5"


def test_qcr_place_times_and_choices_by_hand():
    # 0..10 s at 1 m/s with a stop from 4 to 6 s (positions 0..8 m)
    t_s = np.array([0, 4, 6, 10], float)
    trav = fj.Traverse(
        "hand",
        fj.make_events(np.array([0]), np.array([0]), np.array([0]), np.array([1])),
        (4, 4),
        fj.Positions(t_s * 1e6, np.array([0, 4, 4, 8.0]), "metres"),
    )
    # 2 m at 2 s, 4 m first reached at 4 s (not 6), 6 m at 8 s
    np.testing.assert_allclose(
        qcr_place_percent.place_times(trav, np.array([0.0, 2, 4, 6, 8])),
        np.array([0, 2, 4, 8, 10]) * 1e6,
    )
    times = {"a": np.array([0.0, 1, 4]), "b": np.array([0.0, 3, 4])}
    fr = np.array([0.0, 50, 100])
    got = qcr_place_percent.percent_positions(times, "mean-fraction", fr)
    np.testing.assert_allclose(got["a"].values[:, 0], [0, 50, 100])  # (25 + 75) / 2
    got = qcr_place_percent.percent_positions(times, "time-fraction", fr)
    np.testing.assert_allclose(got["b"].values[:, 0], [0, 75, 100])
    got = qcr_place_percent.percent_positions(times, "table", np.array([0.0, 10, 100]))
    np.testing.assert_allclose(got["a"].values[:, 0], [0, 50, 100])


def test_qcr_place_percent_runs(cache, pair, tmp_path):
    argv = ["--windows", "5ms", "--methods", "flash", "--max-queries", "20"]
    assert qcr_place_percent.main(_argv(cache, tmp_path, *argv, "--margin", str(MARGIN))) == 0
    _outputs(tmp_path, "qcr_place_percent")
    (row,) = _json(tmp_path / "qcr_place_percent.json")
    for c in qcr_place_percent.CHOICES[1:]:
        assert row[f"delta_{c}"] == pytest.approx(row[f"recall@1_{c}"] - row["recall@1_true"])
        assert 0 <= row[f"jaccard_{c}"] <= 1
