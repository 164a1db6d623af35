"""Tests of the experiment runner (flash_jax/evaluation.py).

The traverses are built by hand so that the answers are known without running
the code under test: every reference window shows one distinct random pattern
of frame pixels ("place" ``i`` at ``i`` metres), and each query window shows
an exact copy of one place's pattern. An exact copy is the unique best match
of Flash (``S_w = |Q|`` only for ``R == Q``) and of SAD (distance 0), so the
top-1 match is the shown place, and the query's position decides by design
whether that match is correct.

Flash compiles one kernel per shape and ``k``; the tests keep to few
shapes (4-word frames, 200 references, 6 queries) so the file stays fast.
"""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import flash_jax.evaluation as evaluation
from flash_jax import (
    EVENT_DTYPE,
    Positions,
    QuerySubset,
    ReferenceDatabase,
    Traverse,
    count_frames,
    evaluate,
    get_method,
    match_is_correct,
    packed_frames,
    recall_at_n,
    save_table,
)
from flash_jax import tcm_cdf_at as fj_tcm_cdf_at
from flash_jax.evaluation import TABLE_COLUMNS, aggregate_pairs, tcm_column
from flash_jax.metrics import tcm_cdf_at_subset
from flash_jax.search import DenseIndex

SENSOR = (32, 16)  # 2x2 sensor pixels per frame pixel
FRAME = (16, 8)  # 128 pixels = 4 packed words
W = 250  # us
N_PLACES = 200
CELLS_PER_PLACE = 10

# The query: which place each of its 6 windows shows, and whether its position
# is that place's (correct) or 50 m away from it (incorrect).
SHOWN = np.array([17, 3, 150, 42, 99, 120])
CORRECT = np.array([True, False, False, False, False, True])
# recall@1 = 2/6; TCM (1-based t = 1, 6) = 1, 5 windows; the 1 ms horizon at
# 0.25 ms windows is floor(1000 / 250) = 4 windows -> only TCM 1 counts: 1/6.
RECALL1 = 2 / 6
TCM_CDF_1MS = 1 / 6


def _place_cells(n_places=N_PLACES, seed=0):
    rng = np.random.default_rng(seed)
    cells = [
        rng.choice(FRAME[0] * FRAME[1], size=CELLS_PER_PLACE, replace=False)
        for _ in range(n_places)
    ]
    assert len({tuple(sorted(c)) for c in cells}) == n_places  # all patterns distinct
    return cells


CELLS = _place_cells()


def _events(places, window_us=W):
    """Window ``i`` holds one event per cell of ``places[i]``, the first cell twice
    (at the window's first and last microsecond, so every window is complete)."""
    out = []
    for i, place in enumerate(places):
        t0 = i * window_us
        cells = CELLS[place]
        offsets = np.linspace(0, window_us - 2, len(cells)).astype(np.int64)
        for c, off in zip(cells, offsets, strict=True):
            fx, fy = c % FRAME[0], c // FRAME[0]
            out.append((t0 + off, 2 * fx + 1, 2 * fy, 1))
        fx, fy = cells[0] % FRAME[0], cells[0] // FRAME[0]
        out.append((t0 + window_us - 1, 2 * fx, 2 * fy + 1, 0))
    ev = np.array(out, dtype=EVENT_DTYPE)
    return ev[np.argsort(ev["t"], kind="stable")]


def _traverse(name, places, positions_m, *, kind="metres", sensor=SENSOR):
    starts = np.arange(len(places), dtype=np.float64) * W
    return Traverse(
        name=name,
        events=_events(places),
        sensor_size=sensor,
        positions=Positions(times_us=starts, values=np.asarray(positions_m, float), kind=kind),
    )


@pytest.fixture(scope="module")
def pair():
    ref = _traverse("ref", list(range(N_PLACES)), np.arange(N_PLACES))
    q_pos = np.where(CORRECT, SHOWN, SHOWN + 50)
    qry = _traverse("query", list(SHOWN), q_pos)
    return ref, qry


def _direct(ref, qry, name, window, k, **options):
    """One method called directly, as a user would: (indices, correct)."""
    method = get_method(name, **options)
    if method.frames == "binary":
        rf, rt = packed_frames(ref.events, window, sensor_size=SENSOR, frame_size=FRAME)
        qf, qt = packed_frames(qry.events, window, sensor_size=SENSOR, frame_size=FRAME)
    else:
        rf, rt = count_frames(
            ref.events, window, sensor_size=SENSOR, frame_size=FRAME, dtype=np.uint8
        )
        qf, qt = count_frames(
            qry.events, window, sensor_size=SENSOR, frame_size=FRAME, dtype=np.uint8
        )
    idx, _ = method.match(method.prepare(rf), qf, k=k)
    idx = np.asarray(idx)
    correct = match_is_correct(
        qry.positions.at(qt), ref.positions.at(rt), idx, tolerance=0.5, kind="metres"
    )
    return idx, correct


# --------------------------------------------------------------------------- the table


def test_rows_match_calling_each_method_directly(pair):
    ref, qry = pair
    methods = ("flash", "sad", "zoom")
    result = evaluate(
        ref, qry, windows=["0.25ms"], methods=methods, tolerance=0.5, frame_size=FRAME, top_n=5
    )
    assert [r["method"] for r in result.rows] == list(methods)
    for row in result.rows:
        assert set(row) == set(TABLE_COLUMNS)
        name = row["method"]
        idx, correct = _direct(ref, qry, name, W, 5)
        np.testing.assert_array_equal(result.matches[(name, 250.0)], idx)
        np.testing.assert_array_equal(result.correct[(name, 250.0)], correct[:, 0])
        assert row["recall@1"] == recall_at_n(correct, 1)
        assert row["recall@5"] == recall_at_n(correct, 5)
        assert math.isnan(row["recall@10"]) and math.isnan(row["recall@20"])  # top_n=5
        # places at 0..199 m, tolerance 0.5 m: a query has one true match, but the
        # one at 150 + 50 = 200 m has none -> (5/6) / 200
        assert row["chance_recall@1"] == pytest.approx(5 / 6 / N_PLACES)
        assert row["window_us"] == 250.0 and row["window_ms"] == 0.25
        assert (row["n_ref"], row["n_query"], row["n_query_windows"]) == (N_PLACES, 6, 6)
        assert row["query_step"] == 1
        assert row["query_subset"] == "every window"
        assert row["seconds"] >= 0 and row["frame_seconds"] >= 0
    # independent of the code under test: the exact copies are found and the
    # designed correctness gives recall@1 = 2/6 and a TCM CDF@1ms of 1/6
    for name in ("flash", "sad"):
        np.testing.assert_array_equal(result.matches[(name, 250.0)][:, 0], SHOWN)
        np.testing.assert_array_equal(result.correct[(name, 250.0)], CORRECT)
        row = next(r for r in result.rows if r["method"] == name)
        assert row["recall@1"] == RECALL1
        assert row["tcm_cdf@1ms"] == TCM_CDF_1MS
    # SAD's best distances are all 0 (exact copies): one threshold accepts all 6,
    # precision = recall = 2/6, AUC = (2/6)^2; no threshold reaches 99 % precision
    sad = next(r for r in result.rows if r["method"] == "sad")
    assert sad["pr_auc"] == pytest.approx(RECALL1**2)
    assert sad["recall@100%precision"] == 0.0 and sad["recall@99%precision"] == 0.0
    np.testing.assert_array_equal(result.confidence[("sad", 250.0)], np.zeros(6))
    # Flash's best score of an exact copy is |Q|: confidence = the query's pixel count
    q_packed, _ = packed_frames(qry.events, W, sensor_size=SENSOR, frame_size=FRAME)
    pops = np.bitwise_count(q_packed).sum(axis=1).astype(float)
    np.testing.assert_array_equal(result.confidence[("flash", 250.0)], pops)


class _ExactLookup:
    """A stand-in method (no kernel to compile): the first reference frame equal to
    the query frame (index 0 if none); records the frames it was given (binary
    methods get the reference database, as Flash does)."""

    higher_is_better = True

    def __init__(self, name, frames, log):
        self.name, self.frames, self.log = name, frames, log

    def prepare(self, ref_frames):
        self.log.append((self.name, "prepare", ref_frames))
        return ref_frames

    def match(self, db, query_frames, *, k=None):
        self.log.append((self.name, "match", query_frames))
        ref = np.asarray(db.packed if isinstance(db, ReferenceDatabase) else db)
        ref = ref.reshape(len(ref), -1)
        idx = np.zeros(len(query_frames), np.int32)
        for q, frame in enumerate(np.asarray(query_frames).reshape(len(query_frames), -1)):
            hits = np.flatnonzero((ref == frame).all(axis=1))
            idx[q] = hits[0] if hits.size else 0
        idx = np.repeat(idx[:, None], k, axis=1)
        return idx, np.zeros(idx.shape, np.float32)


@pytest.fixture
def fake_methods(monkeypatch):
    """Methods ``bin-a``, ``bin-b`` (packed frames), ``cnt-a``, ``cnt-b`` (counts)."""
    log = []
    real = evaluation.get_method

    def get(name, **options):
        if name[:4] in ("bin-", "cnt-"):
            return _ExactLookup(name, "binary" if name[:3] == "bin" else "count", log)
        return real(name, **options)

    monkeypatch.setattr(evaluation, "get_method", get)
    return log


def test_frames_built_once_per_window_and_shared(pair, monkeypatch, fake_methods):
    ref, qry = pair
    calls = {"binary": [], "count": []}

    def counting(kind, fn):
        def wrapper(events, window, **kw):
            calls[kind].append((len(events), float(window)))
            return fn(events, window, **kw)

        return wrapper

    monkeypatch.setattr(evaluation, "packed_frames", counting("binary", packed_frames))
    monkeypatch.setattr(evaluation, "count_frames", counting("count", count_frames))
    labels = []
    names = ["bin-a", "cnt-a", "bin-b", "cnt-b"]
    result = evaluate(
        ref,
        qry,
        windows=[250, "0.5ms"],
        methods=names,
        tolerance=0.5,
        frame_size=FRAME,
        top_n=5,
        progress=labels.append,
    )
    expected = sorted((n, w) for w in (250.0, 500.0) for n in (len(ref.events), len(qry.events)))
    assert sorted(calls["binary"]) == expected  # once per (traverse, window), not per method
    assert sorted(calls["count"]) == expected
    assert [(r["method"], r["window_us"]) for r in result.rows] == [
        (m, w) for w in (250.0, 500.0) for m in names
    ]
    assert len(labels) == 8
    # the two methods of a kind got the very same arrays at each window
    for w in range(2):
        step = fake_methods[8 * w : 8 * (w + 1)]
        given = {(name, what): arr for name, what, arr in step}
        for what in ("prepare", "match"):
            assert given[("bin-a", what)] is given[("bin-b", what)]
            assert given[("cnt-a", what)] is given[("cnt-b", what)]
        database = given[("bin-a", "prepare")]
        assert isinstance(database, ReferenceDatabase) and database.packed.dtype == np.uint32
        window = 250 * (w + 1)
        want, starts = packed_frames(ref.events, window, sensor_size=SENSOR, frame_size=FRAME)
        np.testing.assert_array_equal(database.packed, want)
        np.testing.assert_array_equal(database.times_us, starts)
        np.testing.assert_array_equal(database.positions, ref.positions.at(starts))
        assert database.config.frame_size == FRAME and database.config.window_us == window
        assert given[("cnt-a", "prepare")].shape == (N_PLACES // (w + 1), FRAME[1], FRAME[0])
    by_window = {w: [r for r in result.rows if r["window_us"] == w] for w in (250.0, 500.0)}
    assert {(r["n_ref"], r["n_query"]) for r in by_window[250.0]} == {(200, 6)}
    assert {(r["n_ref"], r["n_query"]) for r in by_window[500.0]} == {(100, 3)}
    # exact copies found by both frame kinds: the designed correctness
    for r in by_window[250.0]:
        np.testing.assert_array_equal(result.matches[(r["method"], 250.0)][:, 0], SHOWN)
        assert r["recall@1"] == RECALL1 and r["tcm_cdf@1ms"] == TCM_CDF_1MS


def test_flash_methods_share_one_database_index_per_window(pair, monkeypatch):
    ref, qry = pair
    built = []
    real = DenseIndex.build.__func__

    def counting(cls, packed_refs, **options):
        built.append(len(packed_refs))
        return real(cls, packed_refs, **options)

    monkeypatch.setattr(DenseIndex, "build", classmethod(counting))
    result = evaluate(
        ref,
        qry,
        windows=[250, "0.5ms"],
        methods=["flash", "flash-norac"],
        tolerance=0.5,
        frame_size=FRAME,
        top_n=3,
    )
    assert built == [N_PLACES, N_PLACES // 2]  # one dense index per window, shared
    for name in ("flash", "flash-norac"):  # what a user gets calling the method directly
        idx, _ = _direct(ref, qry, name, W, 3)
        np.testing.assert_array_equal(result.matches[(name, 250.0)], idx)
    np.testing.assert_array_equal(result.matches[("flash", 250.0)][:, 0], SHOWN)


# --------------------------------------------------------------------------- subsets


STARTS = np.arange(10, dtype=np.float64) * 250.0


@pytest.mark.parametrize(
    "subset, indices, step",
    [
        pytest.param(QuerySubset(), list(range(10)), 1, id="all"),
        pytest.param(QuerySubset(step=3), [0, 3, 6, 9], 3, id="step-3"),
        pytest.param(QuerySubset(step=10), [0], 10, id="step-equals-n"),
        # [t0, t1): 500 included, 1500 excluded
        pytest.param(QuerySubset(t_range_us=(500, 1500)), [2, 3, 4, 5], 1, id="t-range-edges"),
        pytest.param(QuerySubset(t_range_us=(501, 1501)), [3, 4, 5, 6], 1, id="t-range-inner"),
        pytest.param(QuerySubset(step=2, t_range_us=(500, 2500)), [2, 4, 6, 8], 2, id="range-step"),
        # ceil(10 / 4) = 3 -> 4 evenly spaced
        pytest.param(QuerySubset(max_queries=4), [0, 3, 6, 9], 3, id="max-4"),
        pytest.param(QuerySubset(max_queries=10), list(range(10)), 1, id="max-not-reached"),
        pytest.param(QuerySubset(max_queries=1), [0], 10, id="max-1"),
        # every 2nd leaves 5 > 3 -> the step grows to ceil(10 / 3) = 4
        pytest.param(QuerySubset(step=2, max_queries=3), [0, 4, 8], 4, id="step-then-max"),
    ],
)
def test_subset_step_range_max(subset, indices, step):
    idx, got_step, runs = subset.select(STARTS)
    assert idx.tolist() == indices
    assert got_step == step
    assert runs == [(0, len(indices))]


def test_subset_blocks_are_consecutive_and_spread():
    starts = np.arange(100, dtype=np.float64) * 250.0
    idx, step, runs = QuerySubset(blocks=3, block_size=5).select(starts)
    # firsts at linspace(0, 95, 3) = 0, 47.5, 95 -> 0, 48 (round half to even), 95
    assert idx.tolist() == [0, 1, 2, 3, 4, 48, 49, 50, 51, 52, 95, 96, 97, 98, 99]
    assert step == 1
    assert runs == [(0, 5), (5, 10), (10, 15)]
    idx, step, runs = QuerySubset(step=2, blocks=2, block_size=3).select(starts[:20])
    # every 2nd window (10 left), runs of 3 at 0 and 7 of those
    assert idx.tolist() == [0, 2, 4, 14, 16, 18]
    assert step == 2 and runs == [(0, 3), (3, 6)]
    # more runs asked for than fit: as many as fit, touching, never overlapping
    idx, _, runs = QuerySubset(blocks=10, block_size=4).select(starts[:12])
    assert idx.tolist() == list(range(12)) and runs == [(0, 4), (4, 8), (8, 12)]


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(0, 300),
    blocks=st.integers(1, 20),
    size=st.integers(1, 40),
    step=st.integers(1, 4),
)
def test_subset_blocks_property(n, blocks, size, step):
    starts = np.arange(n, dtype=np.float64) * 125.0
    idx, got_step, runs = QuerySubset(step=step, blocks=blocks, block_size=size).select(starts)
    assert got_step == step
    avail = len(range(0, n, step))
    eff = min(size, avail)
    n_runs = min(blocks, avail // eff) if eff else 0
    assert len(runs) == n_runs
    assert len(idx) == n_runs * eff
    assert np.all(np.diff(idx) > 0)  # increasing: runs never overlap
    assert np.all(idx % step == 0) and np.all(idx < max(n, 1))
    for b, e in runs:
        assert e - b == eff
        assert np.all(np.diff(idx[b:e]) == step)  # consecutive (selected) windows
    if n_runs >= 2:
        firsts = np.array([idx[b] for b, _ in runs]) // step
        # evenly spread: first run at the start, last run at the end, gaps within 1
        assert firsts[0] == 0 and firsts[-1] == avail - eff
        gaps = np.diff(firsts)
        assert gaps.max() - gaps.min() <= 1


def test_subset_validation():
    with pytest.raises(ValueError, match="step"):
        QuerySubset(step=0)
    with pytest.raises(ValueError, match="block_size"):
        QuerySubset(block_size=0)
    with pytest.raises(ValueError, match="max_queries"):
        QuerySubset(max_queries=0)
    with pytest.raises(ValueError, match="either"):
        QuerySubset(blocks=2, max_queries=3)
    with pytest.raises(ValueError, match="t0 < t1"):
        QuerySubset(t_range_us=(5, 5))


def test_subset_in_evaluate_rows_describe_it(pair, fake_methods):
    ref, qry = pair
    cases = [
        # windows 1..4 of the 6: correct = F F F F
        (QuerySubset(t_range_us=(250, 1250)), [1, 2, 3, 4], 1, "[250, 1250) us", 0.0),
        # windows 0 and 3 (step 3): correct = T F; 0.75 ms spacing > the 0.5 ms horizon
        (QuerySubset(max_queries=2), [0, 3], 3, "every 3", 0.0),
        # runs (0, 1) and (4, 5), lead-in 2 windows (2, 3) before the second run;
        # whole-traverse TCMs (T F F F F T): 1 at window 0, 5 at window 5; horizon
        # 0.5 ms = 2 windows: only window 0 counts -> 1 of the 4 scored (restarting
        # t_0 at each run would have counted window 5 too: 2/4)
        (QuerySubset(blocks=2, block_size=2), [0, 1, 4, 5], 1, "2 runs of 2", 1 / 4),
        # 10 runs asked for, 2 of 3 fit: T F F | F F T; TCM 1 | 5 -> 1 of 6
        (QuerySubset(blocks=10, block_size=3), [0, 1, 2, 3, 4, 5], 1, "2 runs of 3", 1 / 6),
    ]
    for subset, chosen, step, text, tcm in cases:
        result = evaluate(
            ref,
            qry,
            windows=[W],
            methods=["cnt-a"],
            tolerance=0.5,
            frame_size=FRAME,
            query_subset=subset,
            top_n=1,
            horizon_ms=0.5,
        )
        (row,) = result.rows
        expect = CORRECT[chosen]
        np.testing.assert_array_equal(result.correct[("cnt-a", 250.0)], expect)
        np.testing.assert_array_equal(result.matches[("cnt-a", 250.0)][:, 0], SHOWN[chosen])
        assert row["n_query"] == len(chosen) and row["n_query_windows"] == 6
        assert row["query_step"] == step
        assert text in row["query_subset"], row["query_subset"]
        assert row["recall@1"] == expect.sum() / len(chosen)
        # the column is named from horizon_ms (it was "tcm_cdf@1ms" whatever the horizon)
        assert row["tcm_cdf@0.5ms"] == tcm and "tcm_cdf@1ms" not in row
        assert tcm_column(0.5) in row and tcm_column(1.0) == "tcm_cdf@1ms"
    # describe() states what was evaluated
    assert "every 3" in QuerySubset(step=3).describe(3)
    assert QuerySubset().describe(1) == "every window"


# --------------------------------------------------------------------------- TCM lead-in


def test_lead_in_selection_by_hand():
    starts = np.arange(100, dtype=np.float64) * 125.0
    # runs of 5 at 0, 48, 95 (as test_subset_blocks_are_consecutive_and_spread);
    # 1 ms at 0.125 ms = 8 lead-in windows, none before the first run (t_0 there)
    sel = QuerySubset(blocks=3, block_size=5).select_with_lead_in(
        starts, window_us=125, lead_in_ms=1.0
    )
    assert sel.lead_in == 8
    want = list(range(0, 5)) + list(range(40, 53)) + list(range(87, 100))
    assert sel.indices.tolist() == want
    assert sel.positions.tolist() == want
    assert sel.indices[sel.scored].tolist() == [0, 1, 2, 3, 4, 48, 49, 50, 51, 52] + list(
        range(95, 100)
    )
    # ceil: 1 ms / 0.3 ms -> 4 windows of lead-in; step 2 -> spacing 0.25 ms -> 4 too
    sel = QuerySubset(blocks=2, block_size=3).select_with_lead_in(
        starts[:20], window_us=300, lead_in_ms=1.0
    )
    assert sel.lead_in == 4 and sel.indices.tolist() == [0, 1, 2, 13, 14, 15, 16, 17, 18, 19]
    sel = QuerySubset(step=2, blocks=2, block_size=3).select_with_lead_in(
        starts[:20], window_us=125, lead_in_ms=1.0
    )
    assert sel.lead_in == 4 and sel.step == 2
    assert sel.indices.tolist() == [0, 2, 4, 6, 8, 10, 12, 14, 16, 18]
    assert sel.positions.tolist() == list(range(10))
    assert sel.scored.tolist() == [True] * 3 + [False] * 4 + [True] * 3


def test_tcm_hit_just_before_a_run():
    # whole sequence: hit at window 9, run of scored windows 10..14, hit at 11
    correct = np.zeros(30, bool)
    correct[[9, 11]] = True
    full = correct[:15]
    sel = QuerySubset(t_range_us=(0, 15 * 250), blocks=1, block_size=5)
    starts = np.arange(30) * 250.0
    chosen = sel.select_with_lead_in(starts, window_us=250, lead_in_ms=1.0)
    # one run of 5 spread over the 15 windows of the range: linspace(0, 10, 1) = 0
    assert chosen.indices[chosen.scored].tolist() == [0, 1, 2, 3, 4]
    # place the run at 10..14 by hand instead: lead-in 6..9 holds the hit at 9
    positions = np.arange(6, 15)
    scored = positions >= 10
    got = tcm_cdf_at_subset(full[positions], positions, 250, scored=scored)
    # window 11: TCM 2 (from the hit at 9, in the lead-in) <= 4 -> 1 of 5
    assert got == 1 / 5
    # timed from the run's start (the old estimator) it would also be TCM 2 here,
    # but with the hit at 9 moved to 5 (outside the lead-in) the TCM is 6 > 4:
    moved = np.zeros(15, bool)
    moved[[5, 11]] = True
    assert tcm_cdf_at_subset(moved[positions], positions, 250, scored=scored) == 0.0
    # and a lead-in shorter than the horizon is refused, not guessed
    with pytest.raises(ValueError, match="lead-in"):
        tcm_cdf_at_subset(moved[8:15], np.arange(8, 15), 250, scored=np.arange(8, 15) >= 10)


@pytest.mark.parametrize("p", [0.01, 0.02, 0.2])
def test_tcm_lead_in_estimate_is_unbiased(p):
    """Random runs of 40 with lead-in: the mean estimate is the whole-traverse CDF."""
    rng = np.random.default_rng(int(p * 1000))
    n, size, n_runs, tau = 200_000, 40, 10, 8  # 0.125 ms windows, 1 ms horizon
    full = rng.random(n) < p
    truth = fj_tcm_cdf_at(full, 125)
    # indicator of "correct and TCM <= tau" on the whole traverse: the estimate of
    # a subset must be its exact mean over the scored windows
    gap = np.diff(np.concatenate([[-1], np.flatnonzero(full)]))
    counts = np.zeros(n, bool)
    counts[np.flatnonzero(full)[gap <= tau]] = True
    estimates, restart = [], []
    for _ in range(300):
        firsts = np.sort(rng.choice(n // size - 1, n_runs, replace=False)) * size + size
        scored_pos = (firsts[:, None] + np.arange(size)).ravel()
        lead = (firsts[:, None] - tau + np.arange(tau)).ravel()
        positions = np.union1d(scored_pos, lead)
        scored = np.isin(positions, scored_pos)
        est = tcm_cdf_at_subset(full[positions], positions, 125, scored=scored)
        assert est == counts[scored_pos].mean()
        estimates.append(est)
        restart.append(np.mean([fj_tcm_cdf_at(full[f : f + size], 125) for f in firsts]))
    se = np.std(estimates) / np.sqrt(len(estimates))
    assert abs(np.mean(estimates) - truth) <= 4 * se + 1e-12
    if p <= 0.02:  # the old estimator is far off at low recall (>= 2x)
        assert np.mean(restart) > 1.8 * truth


# --------------------------------------------------------------------------- errors


def test_errors(pair):
    ref, qry = pair
    kw = dict(windows=[W], methods=["sad"], tolerance=0.5, frame_size=FRAME)
    wide = _traverse("wide", list(SHOWN), SHOWN, sensor=(64, 16))
    with pytest.raises(ValueError, match="sensor"):
        evaluate(ref, wide, **kw)
    pct = _traverse("pct", list(SHOWN), SHOWN / 2, kind="percent")
    with pytest.raises(ValueError, match="positions"):
        evaluate(ref, pct, **kw)
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        evaluate(ref, qry, **{**kw, "methods": ["sad", "nope"]})
    with pytest.raises(ValueError, match="window"):
        evaluate(ref, qry, **{**kw, "windows": []})
    with pytest.raises(ValueError, match="method"):
        evaluate(ref, qry, **{**kw, "methods": []})
    with pytest.raises(ValueError, match="selects no window"):
        evaluate(ref, qry, **kw, query_subset=QuerySubset(t_range_us=(1e9, 2e9)))
    with pytest.raises(ValueError, match="no complete"):
        evaluate(ref, qry, **{**kw, "windows": ["1s"]})


# --------------------------------------------------------------------------- save_table


ROWS = [
    {
        "method": "flash",
        "window_ms": 0.125,
        "recall@1": 0.1 + 0.2,
        "n_ref": 3,
        "recall@5": math.nan,
    },
    {
        "method": "sad",
        "window_ms": 1.0,
        "recall@1": np.float32(0.5),
        "n_ref": np.int64(7),
        "recall@5": np.float64(np.inf),
        "extra": "x, y",
    },
]


def test_save_table_csv_round_trip(tmp_path):
    path = save_table(ROWS, tmp_path / "t.csv")
    assert path == tmp_path / "t.csv"
    with open(path, newline="") as f:
        back = list(csv.DictReader(f))
    assert list(back[0]) == ["method", "window_ms", "recall@1", "n_ref", "recall@5", "extra"]
    assert [r["method"] for r in back] == ["flash", "sad"]
    assert float(back[0]["recall@1"]) == 0.1 + 0.2  # floats round-trip exactly
    assert int(back[0]["n_ref"]) == 3 and int(back[1]["n_ref"]) == 7
    assert math.isnan(float(back[0]["recall@5"])) and float(back[1]["recall@5"]) == math.inf
    assert back[0]["extra"] == "" and back[1]["extra"] == "x, y"
    assert os.listdir(tmp_path) == ["t.csv"]


def test_save_table_json_round_trip(tmp_path):
    path = save_table(ROWS, tmp_path / "t.json")
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text  # valid JSON
    back = json.loads(text)
    assert back[0] == {
        "method": "flash",
        "window_ms": 0.125,
        "recall@1": 0.1 + 0.2,
        "n_ref": 3,
        "recall@5": None,
    }
    assert back[1] == {
        "method": "sad",
        "window_ms": 1.0,
        "recall@1": 0.5,
        "n_ref": 7,
        "recall@5": None,
        "extra": "x, y",
    }
    assert os.listdir(tmp_path) == ["t.json"]


class _Unprintable:
    def __str__(self):
        raise RuntimeError("cannot format")

    __repr__ = __str__


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_save_table_is_atomic(tmp_path, suffix):
    path = tmp_path / f"t{suffix}"
    save_table(ROWS[:1], path)
    before = path.read_bytes()
    with pytest.raises(RuntimeError, match="cannot format"):
        save_table([*ROWS, {"method": _Unprintable()}], path)
    assert path.read_bytes() == before  # the old table is intact
    assert os.listdir(tmp_path) == [path.name]  # and no temporary file is left
    with pytest.raises(FileNotFoundError):
        save_table(ROWS, tmp_path / "missing" / f"t{suffix}")
    assert os.listdir(tmp_path) == [path.name]


def test_margin_leaves_out_both_ends():
    starts = np.arange(0.0, 3_000_000.0, 250_000.0)  # 12 windows of 0.25 s
    idx, step, runs = QuerySubset(margin_s=0.5).select(starts)
    # kept: starts in [0.5 s, 2.75 s - 0.5 s] -> 0.5, 0.75, ..., 2.25 s
    np.testing.assert_array_equal(idx, np.arange(2, 10))
    assert (step, runs) == (1, [(0, 8)])
    assert "0.5 s left out at each end" in QuerySubset(margin_s=0.5).describe(1)
    with pytest.raises(ValueError, match="margin_s"):
        QuerySubset(margin_s=-1)


def test_subset_tcm_and_save_table_reject_bad_input(tmp_path):
    correct = np.array([True, False, True])
    for positions in ([0, 2, 1], [-1, 0, 1], [0, 0, 1]):
        with pytest.raises(ValueError, match="increasing"):
            tcm_cdf_at_subset(correct, np.array(positions), 125)
    with pytest.raises(TypeError, match="positions"):
        tcm_cdf_at_subset(correct, np.array([0.0, 1.0, 2.0]), 125)
    with pytest.raises(TypeError, match="bool"):
        tcm_cdf_at_subset(np.array([0.5, 1.0]), np.arange(2), 125)
    with pytest.raises(ValueError, match="no query is scored"):
        tcm_cdf_at_subset(correct, np.arange(3), 125, scored=np.zeros(3, bool))
    with pytest.raises(TypeError, match="dicts"):
        save_table([1, 2], tmp_path / "t.json")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- count dtype


def _hot_events(n_hot, n_spread):
    """Window 0 (0..999 us): ``n_hot`` events on sensor pixel (0, 0) and ``n_spread``
    events spread one per frame pixel; window 1: one event."""
    t = np.concatenate([np.arange(n_hot) % 1000, np.arange(n_spread) % 1000, [1500, 1999]])
    order = np.argsort(t, kind="stable")
    x = np.concatenate([np.zeros(n_hot), (np.arange(n_spread) % 16) * 2, [4, 4]])
    y = np.concatenate([np.zeros(n_hot), (np.arange(n_spread) // 16 % 8) * 2, [6, 6]])
    ev = np.zeros(len(t), EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"] = t[order], x[order], y[order]
    return ev


def test_count_frames_never_saturate_silently():
    kw = dict(sensor_size=SENSOR, frame_size=FRAME)
    hot = _hot_events(300, 10)
    frames, _ = evaluation.safe_count_frames(hot, 1000, **kw)
    assert frames.dtype == np.uint16 and frames[0, 0, 0] == 300 + 1  # + one spread event
    with pytest.raises(ValueError, match="301 events.*uint8"):
        evaluation.safe_count_frames(hot, 1000, dtype=np.uint8, **kw)
    # 400 events in window 0 but at most 4 per pixel: uint8 holds them exactly
    spread = _hot_events(0, 400)
    small, _ = evaluation.safe_count_frames(spread, 1000, dtype=np.uint8, **kw)
    wide, _ = count_frames(spread, 1000, dtype=np.uint16, **kw)
    assert small.dtype == np.uint8 and int(small.max()) == 4
    np.testing.assert_array_equal(small, wide)
    # "auto" with a loose window bound (400 > 255) but no pixel above 4: uint8
    auto, _ = evaluation.safe_count_frames(spread, 1000, **kw)
    assert auto.dtype == np.uint8
    np.testing.assert_array_equal(auto, wide)
    few, _ = evaluation.safe_count_frames(_hot_events(3, 3), 1000, **kw)
    assert few.dtype == np.uint8
    with pytest.raises(TypeError, match="count_dtype"):
        evaluation.safe_count_frames(hot, 1000, dtype=np.float32, **kw)


def test_mean_sampling_is_scaled_to_the_frames_unless_given(pair):
    from flash_jax.pixel_selection import mean_sampling_options

    ref, qry = pair
    name = "sparse-event-vpr-mean-sampling"
    kw = dict(windows=[W], methods=[name], tolerance=0.5, frame_size=FRAME, top_n=1)
    opts = mean_sampling_options(FRAME, window_us=W, sensor_size=SENSOR)
    assert opts["exclusion_radius"] == pytest.approx(7 * 16 / 32)
    refs, _ = count_frames(ref.events, W, sensor_size=SENSOR, frame_size=FRAME, dtype=np.uint8)
    qs, _ = count_frames(qry.events, W, sensor_size=SENSOR, frame_size=FRAME, dtype=np.uint8)
    for user in ({"n_pixels": 20}, {"exclusion_radius": 0.0, "n_pixels": 30}):
        method = get_method(name, **{**opts, **user})
        want = np.asarray(method.match(method.prepare(refs), qs, k=1)[0])[:, 0]
        got = evaluate(ref, qry, **kw, method_options={name: user})
        np.testing.assert_array_equal(got.matches[(name, float(W))][:, 0], want)


# --------------------------------------------------------------------------- several pairs


def test_evaluate_pairs_per_pair_and_mean(pair):
    from flash_jax import evaluate_pairs

    ref, qry = pair
    # a second query: the same shown places, all at their true positions (6/6 correct)
    qry2 = _traverse("query2", list(SHOWN), SHOWN.astype(float))
    kw = dict(windows=[W], methods=["sad"], tolerance=0.5, frame_size=FRAME, top_n=1)
    got = evaluate_pairs([(ref, qry), (ref, qry2)], **kw)
    assert got.pairs == [("ref", "query"), ("ref", "query2")]
    assert [r["pair"] for r in got.rows] == ["ref -> query", "ref -> query2"]
    assert [r["recall@1"] for r in got.rows] == [RECALL1, 1.0]
    (mean,) = got.summary
    assert mean["n_pairs"] == 2 and mean["method"] == "sad"
    assert mean["mean_recall@1"] == pytest.approx((RECALL1 + 1.0) / 2)
    assert math.isnan(mean["mean_recall@5"])  # top_n=1: no pair has it
    one = evaluate(ref, qry2, **kw)
    assert got.rows[1]["recall@1"] == one.rows[0]["recall@1"]
    with pytest.raises(ValueError, match="at least one"):
        evaluate_pairs([], **kw)
    pct = _traverse("pct", list(SHOWN), SHOWN / 2, kind="percent")
    with pytest.raises(ValueError, match="mix position kinds"):
        evaluate_pairs([(ref, qry), (pct, pct)], **kw)


# --------------------------------------------------------------------------- sequence rows


def test_sequence_rows_equal_a_numpy_sequence_matcher(pair):
    """flash+seq3 / sad+seq3 against sequence sums of the full score matrix in numpy."""
    from flash_jax import flash_scores
    from flash_jax.sequence import velocity_offsets

    ref, qry = pair
    result = evaluate(
        ref,
        qry,
        windows=[W],
        methods=["flash", "sad"],
        tolerance=0.5,
        frame_size=FRAME,
        top_n=3,
        sequence_length=3,
        velocities=[0, 1],
    )
    assert [r["method"] for r in result.rows] == ["flash", "flash+seq3", "sad", "sad+seq3"]
    rq, _ = packed_frames(ref.events, W, sensor_size=SENSOR, frame_size=FRAME)
    qp, _ = packed_frames(qry.events, W, sensor_size=SENSOR, frame_size=FRAME)
    rc, _ = count_frames(ref.events, W, sensor_size=SENSOR, frame_size=FRAME, dtype=np.uint8)
    qc, _ = count_frames(qry.events, W, sensor_size=SENSOR, frame_size=FRAME, dtype=np.uint8)
    full = {
        "flash": (flash_scores(qp, rq), True),
        "sad": (
            np.abs(qc.reshape(6, 1, -1).astype(int) - rc.reshape(1, N_PLACES, -1)).sum(-1),
            False,
        ),
    }
    offsets = velocity_offsets(3, [0, 1])
    for name, (mat, higher) in full.items():
        want_idx = []
        for t in range(6):
            best = np.full(N_PLACES, -np.inf if higher else np.inf)
            for off in offsets:
                for r in range(N_PLACES):
                    hist = [i for i in range(3) if t - i >= 0]
                    if any(r - off[i] < 0 for i in hist):
                        continue
                    total = 0.0
                    for i in hist:
                        total += float(mat[t - i, r - off[i]])
                    best[r] = max(best[r], total) if higher else min(best[r], total)
            key = best if higher else -best
            want_idx.append(np.lexsort((np.arange(N_PLACES), -key))[:3])
        got = result.matches[(f"{name}+seq3", 250.0)]
        np.testing.assert_array_equal(got, np.array(want_idx))
        row = next(r for r in result.rows if r["method"] == f"{name}+seq3")
        correct = match_is_correct(
            qry.positions.at(np.arange(6) * W),
            ref.positions.at(np.arange(N_PLACES) * W),
            np.array(want_idx),
            tolerance=0.5,
            kind="metres",
        )
        assert row["recall@1"] == recall_at_n(correct, 1)
    with pytest.raises(ValueError, match="sequence_length"):
        evaluate(
            ref,
            qry,
            windows=[W],
            methods=["sad"],
            tolerance=0.5,
            frame_size=FRAME,
            sequence_length=1,
        )


def test_pairs_average_the_tcm_column_of_their_horizon():
    # rows of two pairs evaluated with horizon_ms=0.5: their TCM column is averaged under
    # its own name (the mean of 0.25 and 0.75), and no 1 ms column is made up
    rows = [
        {"method": "flash", "window_us": 250.0, "pair": p, "recall@1": r, "tcm_cdf@0.5ms": t}
        for p, r, t in (("a -> b", 0.5, 0.25), ("c -> d", 1.0, 0.75))
    ]
    (mean,) = aggregate_pairs(rows)
    assert mean["mean_tcm_cdf@0.5ms"] == 0.5 and mean["mean_recall@1"] == 0.75
    assert "mean_tcm_cdf@1ms" not in mean and mean["n_pairs"] == 2
