"""Metrics: Recall@N, TCM, subsampling study and event statistics on hand-worked cases."""

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flash_jax.events import make_events
from flash_jax.ground_truth import has_true_match, match_is_correct
from flash_jax.metrics import (
    SUBSAMPLING_FACTORS,
    event_statistics,
    recall_at_n,
    recall_table,
    subsampling_study,
    tcm_cdf,
    tcm_cdf_at,
    tcm_distribution,
    tcm_horizon_windows,
    tcm_values,
    tcm_values_ms,
)

# --------------------------------------------------------------------------- recall


def test_recall_at_n_hand_case():
    # 4 queries, top-3: q0 correct at rank 1, q1 at rank 3, q2 never, q3 (empty query) never.
    correct = np.array(
        [[True, False, True], [False, False, True], [False, False, False], [False, False, False]]
    )
    assert recall_at_n(correct, 1) == 0.25
    assert recall_at_n(correct, 2) == 0.25
    assert recall_at_n(correct, 3) == 0.5
    assert recall_at_n(correct[:, 0]) == 0.25


def test_recall_denominators():
    correct = np.array([True, False, False, False])
    matchable = np.array([True, True, False, False])  # q2, q3 have no true match at all
    assert recall_at_n(correct) == 0.25  # all queries (the paper's)
    assert recall_at_n(correct, denominator="matchable", has_true_match=matchable) == 0.5
    table = recall_table(correct[:, None], ns=(1,), has_true_match=matchable)
    assert table == {"recall@1": 0.25, "recall@1 (matchable)": 0.5, "n_query": 4, "n_matchable": 2}


def test_recall_matchable_from_ground_truth():
    refs = np.array([0.0, 10.0, 20.0])
    queries = np.array([0.5, 9.0, 50.0, 60.0])  # the last two are far from every reference
    matched = np.array([0, 0, 2, 1])
    correct = match_is_correct(queries, refs, matched, tolerance=2.0, kind="percent")
    has = has_true_match(queries, refs, tolerance=2.0, kind="percent")
    assert correct.tolist() == [True, False, False, False]
    assert has.tolist() == [True, True, False, False]
    assert recall_at_n(correct) == 0.25
    assert recall_at_n(correct, denominator="matchable", has_true_match=has) == 0.5


@pytest.mark.parametrize(
    "call, exc, words",
    [
        (lambda: recall_at_n(np.zeros((0,), bool)), ValueError, "empty"),
        (lambda: recall_at_n(np.zeros((3, 2), bool), 3), ValueError, "n must be"),
        (lambda: recall_at_n(np.zeros((3, 2), bool), 0), ValueError, "n must be"),
        (lambda: recall_at_n(np.zeros(3, bool), denominator="some"), ValueError, "denominator"),
        (lambda: recall_at_n(np.zeros(3, bool), denominator="matchable"), ValueError, "needs"),
        (
            lambda: recall_at_n(
                np.ones(3, bool),
                denominator="matchable",
                has_true_match=np.array([True, False, True]),
            ),
            ValueError,
            "query 1",
        ),
        (
            lambda: recall_at_n(
                np.zeros(3, bool), denominator="matchable", has_true_match=np.zeros(3, bool)
            ),
            ValueError,
            "undefined",
        ),
        (
            lambda: recall_at_n(
                np.zeros(3, bool), denominator="matchable", has_true_match=np.zeros(2, bool)
            ),
            ValueError,
            "entries",
        ),
        (lambda: recall_at_n(np.array([0.5, 1.0])), TypeError, "bool"),
    ],
    ids=[
        "empty",
        "n>k",
        "n=0",
        "bad-denominator",
        "no-has",
        "inconsistent",
        "no-matchable",
        "has-length",
        "floats",
    ],
)
def test_recall_validation(call, exc, words):
    with pytest.raises(exc, match=words):
        call()


# --------------------------------------------------------------------------- TCM


DELTA = np.array([0, 1, 1, 0, 0, 1], dtype=bool)


def test_tcm_hand_worked_example():
    # correct queries at n = 2, 3, 6 (1-based) -> TCM = 2-0, 3-2, 6-3.
    np.testing.assert_array_equal(tcm_values(DELTA), [2, 1, 3])
    taus, p = tcm_distribution(DELTA)
    np.testing.assert_array_equal(taus, [1, 2, 3])
    np.testing.assert_allclose(p, [1 / 6, 1 / 6, 1 / 6])
    pts, cdf = tcm_cdf(DELTA, [0, 1, 2, 3, 4, 100])
    np.testing.assert_allclose(cdf, [0, 1 / 6, 2 / 6, 3 / 6, 3 / 6, 3 / 6])
    np.testing.assert_allclose(tcm_values_ms(DELTA, 125), [0.25, 0.125, 0.375])
    # 0.5 ms windows: 1 ms = 2 windows -> F(2) = 2/6.
    assert tcm_cdf_at(DELTA, 500) == pytest.approx(2 / 6)
    assert tcm_cdf_at(DELTA, 500, horizon_ms=1.5) == pytest.approx(3 / 6)


def test_tcm_more_cases():
    np.testing.assert_array_equal(tcm_values(np.array([1, 1, 1], bool)), [1, 1, 1])
    assert tcm_values(np.zeros(5, bool)).size == 0
    taus, p = tcm_distribution(np.zeros(5, bool))
    assert taus.size == 0 and p.size == 0
    assert tcm_cdf_at(np.zeros(5, bool), 125) == 0.0
    # A long gap then a hit: TCM = 10 windows of 125 us = 1.25 ms > 1 ms.
    seq = np.zeros(10, bool)
    seq[-1] = True
    assert tcm_cdf_at(seq, 125) == 0.0
    assert tcm_cdf_at(seq, 100) == pytest.approx(0.1)  # 10 x 0.1 ms = 1 ms: counts


@pytest.mark.parametrize(
    "window_us, horizon_ms, tau",
    [
        (125, 1.0, 8),
        (15.625, 1.0, 64),
        (31.25, 1.0, 32),
        ("62.5", 1.0, 16),
        (750, 1.0, 1),
        (1000, 1.0, 1),
        (1001, 1.0, 0),
        (5000, 1.0, 0),
        (Fraction(1000, 3), 1.0, 3),
        (100.0, 0.3, 3),
        (0.1, 1.0, 10_000),
    ],
    ids=lambda v: str(v),
)
def test_horizon_windows_floor_exact(window_us, horizon_ms, tau):
    assert tcm_horizon_windows(window_us, horizon_ms=horizon_ms) == tau


def test_horizon_validation():
    with pytest.raises(ValueError, match="horizon_ms"):
        tcm_horizon_windows(125, horizon_ms=0)
    with pytest.raises(ValueError):
        tcm_horizon_windows(-1)
    with pytest.raises(TypeError):
        tcm_horizon_windows(None)


def test_tcm_validation():
    with pytest.raises(ValueError, match="top-1"):
        tcm_values(np.zeros((3, 2), bool))
    with pytest.raises(ValueError, match="empty"):
        tcm_cdf_at(np.zeros(0, bool), 125)
    with pytest.raises(TypeError):
        tcm_cdf_at(DELTA, 125, 1.0)  # horizon is keyword-only


@settings(max_examples=80, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=200))
def test_tcm_cdf_properties(seq):
    correct = np.array(seq, dtype=bool)
    values = tcm_values(correct)
    assert values.sum() == (np.flatnonzero(correct)[-1] + 1 if correct.any() else 0)
    taus, p = tcm_distribution(correct)
    assert p.sum() == pytest.approx(correct.sum() / len(correct))
    pts, cdf = tcm_cdf(correct, np.arange(0, len(correct) + 2))
    assert np.all(np.diff(cdf) >= 0)
    assert cdf[0] == 0.0
    assert cdf[-1] == pytest.approx(correct.sum() / len(correct))
    # The step CDF agrees with the cumulative sum of P at its steps.
    steps, at_steps = tcm_cdf(correct)
    np.testing.assert_array_equal(steps, taus)
    np.testing.assert_allclose(at_steps, np.cumsum(p))


# --------------------------------------------------------------------------- subsampling


def _brute_matcher(queries, refs):
    """Nearest reference by a Python loop (ties: lowest index)."""

    def match(idx):
        out = []
        for q in queries:
            d = [abs(q - refs[i]) for i in idx]
            out.append(int(np.argmin(d)))
        return np.array(out)

    return match


def test_subsampling_against_brute_force():
    rng = np.random.default_rng(1)
    refs = np.sort(rng.uniform(0, 100, 64))  # percent along the route
    queries = np.sort(rng.uniform(0, 100, 30))
    rows = subsampling_study(
        _brute_matcher(queries, refs),
        queries,
        refs,
        tolerance=1.0,
        kind="percent",
        factors=(1, 2, 4, 8, 64, 128),
    )
    assert [r["factor"] for r in rows] == [1, 2, 4, 8, 64, 128]
    assert [r["n_ref"] for r in rows] == [64, 32, 16, 8, 1, 1]
    recalls = []
    for f in (1, 2, 4, 8, 64, 128):
        sub = refs[::f]
        nearest = np.array([np.argmin(np.abs(sub - q)) for q in queries])
        recalls.append(np.mean(np.abs(sub[nearest] - queries) <= 1.0))
    np.testing.assert_allclose([r["recall@1"] for r in rows], recalls)
    assert np.isnan(rows[0]["relative_drop"])
    for prev, row in zip(rows, rows[1:], strict=False):
        if prev["recall@1"]:
            assert row["relative_drop"] == pytest.approx(
                (prev["recall@1"] - row["recall@1"]) / prev["recall@1"]
            )
        assert row["relative_drop_vs_full"] == pytest.approx(
            (rows[0]["recall@1"] - row["recall@1"]) / rows[0]["recall@1"]
        )


def test_subsampling_hand_case():
    refs = np.arange(8.0)  # metres
    queries = np.array([0.0, 1.0, 2.0, 3.0])
    rows = subsampling_study(
        _brute_matcher(queries, refs),
        queries,
        refs,
        tolerance=0.0,
        kind="metres",
        factors=(1, 2, 4),
    )
    # factor 2 keeps 0, 2, 4, 6: queries 0 and 2 exact; factor 4 keeps 0, 4: only query 0.
    assert [r["recall@1"] for r in rows] == [1.0, 0.5, 0.25]
    assert [r["relative_drop"] for r in rows][1:] == [0.5, 0.5]
    assert rows[2]["relative_drop_vs_full"] == 0.75


def test_subsampling_default_factors_and_validation():
    assert SUBSAMPLING_FACTORS == (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048)
    refs, queries = np.arange(4.0), np.arange(2.0)
    with pytest.raises(ValueError, match="subset"):
        subsampling_study(
            lambda idx: np.full(2, 3), queries, refs, tolerance=1.0, kind="metres", factors=(2,)
        )
    with pytest.raises(ValueError, match="shape"):
        subsampling_study(lambda idx: np.zeros(3, int), queries, refs, tolerance=1.0, kind="metres")
    with pytest.raises(ValueError, match="positive"):
        subsampling_study(
            lambda idx: np.zeros(2, int),
            queries,
            refs,
            tolerance=1.0,
            kind="metres",
            factors=(1, 0),
        )


# --------------------------------------------------------------------------- event statistics


def _loop_stats(t, x, y, w_us, t0, t_end, sensor, frame):
    """Plain Python over events, with exact rationals: the obviously-correct reference."""
    w = Fraction(w_us)
    n_windows = int((t_end - t0) // w)
    counts = [0] * n_windows
    active = [set() for _ in range(n_windows)]
    for ti, xi, yi in zip(t, x, y, strict=True):
        i = int((Fraction(int(ti)) - t0) // w)
        if 0 <= i < n_windows:
            counts[i] += 1
            active[i].add((int(xi) * frame[0] // sensor[0], int(yi) * frame[1] // sensor[1]))
    if n_windows == 0:
        return 0, float("nan"), float("nan")
    return n_windows, sum(counts) / n_windows, sum(len(a) for a in active) / n_windows


def _random_events(seed, n=600, span=3000, sensor=(346, 260)):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(1000, 1000 + span, n))
    x = rng.integers(0, sensor[0], n)
    y = rng.integers(0, sensor[1], n)
    # Some repeated pixels so that events != active pixels.
    x[::3] = 10
    y[::3] = 7
    return make_events(t, x, y, rng.integers(0, 2, n), sensor_size=sensor)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_event_statistics_against_a_python_loop(seed):
    ev = _random_events(seed)
    sizes = [15.625, 31.25, "62.5", 125, 250, 1000, 2500, 10_000]
    rows = event_statistics(ev, sizes, sensor_size=(346, 260), frame_size=(86, 65))
    t0, t_end = int(ev["t"][0]), int(ev["t"][-1]) + 1
    for row, w in zip(rows, sizes, strict=True):
        n_w, mean_ev, mean_act = _loop_stats(
            ev["t"], ev["x"], ev["y"], Fraction(str(w)), t0, t_end, (346, 260), (86, 65)
        )
        assert row["n_windows"] == n_w and row["span_us"] == t_end - t0
        if n_w == 0:  # no complete window: no mean, and no NaN in its place
            assert row["mean_events"] is None and row["mean_active_pixels"] is None
            assert row["active_fraction"] is None
        else:
            assert row["mean_events"] == pytest.approx(mean_ev, rel=1e-12)
            assert row["mean_active_pixels"] == pytest.approx(mean_act, rel=1e-12)
            assert row["active_fraction"] == pytest.approx(mean_act / 5590, rel=1e-12)
        assert row["window_ms"] == pytest.approx(float(Fraction(str(w))) / 1000)


def test_event_statistics_hand_case():
    # 4x2 sensor downsampled to 2x1; windows of 2.5 us from t0 = 0 to t_end = 10 -> 4 windows.
    t = [0, 1, 2, 3, 5, 9, 10]
    x = [0, 1, 3, 0, 2, 0, 0]
    y = [0, 1, 0, 0, 1, 0, 0]
    ev = make_events(t, x, y, [1] * 7, sensor_size=(4, 2))
    (row,) = event_statistics(ev, [2.5], sensor_size=(4, 2), frame_size=(2, 1), t_start=0, t_end=10)
    # windows [0,2.5): t=0,1,2 -> pixels (0,0),(0,0),(1,0) = 3 events, 2 active
    #         [2.5,5): t=3 -> 1 event, 1 active; [5,7.5): t=5 -> 1, 1; [7.5,10): t=9 -> 1, 1
    #         t=10 is at t_end: outside every complete window.
    assert row["n_windows"] == 4
    assert row["n_events"] == 6
    assert row["mean_events"] == 6 / 4
    assert row["mean_active_pixels"] == 5 / 4


def test_event_statistics_empty_windows_count_and_last_is_dropped():
    ev = make_events([0, 0, 2999], [1, 2, 3], [1, 1, 1], [1, 0, 1], sensor_size=(346, 260))
    (row,) = event_statistics(ev, [1000], sensor_size=(346, 260))
    # Span [0, 3000): 3 windows, the middle one empty.
    assert row["n_windows"] == 3 and row["mean_events"] == 1.0
    assert row["mean_active_pixels"] == pytest.approx(2 / 3)  # x=1,2 -> same block 0
    (row,) = event_statistics(ev, [2000], sensor_size=(346, 260))
    assert row["n_windows"] == 1 and row["n_events"] == 2  # 2999 is in the dropped window


def test_event_statistics_fractional_window_is_exact_over_many_windows():
    # 10^6 windows of 15.625 us: the event at t0 + 15,625,000 - 1 is in window 999,999.
    t = np.array([0, 15_625, 15_625_000 - 1, 15_625_000])
    ev = make_events(t, [0] * 4, [0] * 4, [1] * 4, sensor_size=(346, 260))
    (row,) = event_statistics(ev, [15.625], sensor_size=(346, 260), t_end=15_625_000)
    assert row["n_windows"] == 1_000_000
    assert row["n_events"] == 3


def test_event_statistics_counts_active_pixels_beyond_int64_keys():
    """With more windows than int64 keys of (window, pixel) hold (~1.65e15 for 86x65),
    the active-pixel count is still exact. Window D = ceil(2**64 / 5590) gives
    D * 5590 = 2**64 + 2324: the pairs (0, pixel 2324) and (D, pixel 0) would share
    one wrapped key. A Python set of pairs is the reference."""
    d = -(-(2**64) // 5590)
    t = np.array([0, 0, 5, d, d, d + 7])
    x = np.array([9, 5, 4, 1, 1, 100])  # (x, y) = (9, 108) -> pixel 27 * 86 + 2 = 2324
    y = np.array([108, 0, 4, 0, 0, 50])  # (1, 0) -> pixel 0
    ev = make_events(t, x, y, [1] * 6, sensor_size=(346, 260))
    t_end = d + 8  # 1 us windows: 3.3e15 of them
    (row,) = event_statistics(ev, [1], sensor_size=(346, 260), t_start=0, t_end=t_end)
    pairs = {
        (int(ti), int(yi) * 65 // 260 * 86 + int(xi) * 86 // 346) for ti, xi, yi in zip(t, x, y)
    }
    assert (0, 2324) in pairs and (d, 0) in pairs and len(pairs) == 5
    assert row["n_windows"] == t_end and row["n_events"] == 6
    assert row["mean_active_pixels"] == len(pairs) / t_end


def test_event_statistics_validation():
    ev = _random_events(0, n=10)
    empty = make_events([], [], [], [], sensor_size=(346, 260))
    with pytest.raises(ValueError, match="t_start must be given"):
        event_statistics(empty, [125], sensor_size=(346, 260))
    (row,) = event_statistics(empty, [125], sensor_size=(346, 260), t_start=0, t_end=1000)
    assert row["n_windows"] == 8 and row["mean_events"] == 0.0
    with pytest.raises(ValueError, match="before t_start"):
        event_statistics(ev, [125], sensor_size=(346, 260), t_start=10**9)
    # Events before t_start are outside every window, like the frame builders'.
    t1 = int(ev["t"][0]) + 1
    (row,) = event_statistics(ev, [1], sensor_size=(346, 260), t_start=t1)
    assert row["n_events"] == np.count_nonzero(ev["t"] >= t1)
    with pytest.raises(ValueError, match="positive"):
        event_statistics(ev, [0], sensor_size=(346, 260))
    with pytest.raises(ValueError, match="empty"):
        event_statistics(ev, [], sensor_size=(346, 260))
    with pytest.raises(TypeError):
        event_statistics(np.zeros(3), [125], sensor_size=(346, 260))
