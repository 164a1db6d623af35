"""Ground truth: distances per kind, tolerance edges, has_true_match against brute force."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flash_jax.ground_truth import (
    EARTH_RADIUS_M,
    distance,
    has_true_match,
    haversine_m,
    match_is_correct,
)


def _great_circle_by_vectors(lat1, lon1, lat2, lon2):
    """Independent formula: angle between unit vectors via atan2(|u x v|, u . v)."""

    def unit(lat, lon):
        lat, lon = math.radians(lat), math.radians(lon)
        return np.array(
            [math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)]
        )

    u, v = unit(lat1, lon1), unit(lat2, lon2)
    return EARTH_RADIUS_M * math.atan2(np.linalg.norm(np.cross(u, v)), float(u @ v))


# --------------------------------------------------------------------------- distances


def test_one_degree_of_latitude_is_111_2_km():
    d = haversine_m([[0.0, 153.0]], [[1.0, 153.0]])[0]
    assert d == pytest.approx(6371008.8 * math.pi / 180)
    assert d == pytest.approx(111_195.08, abs=0.01)


@pytest.mark.parametrize(
    "a, b",
    [
        ((-27.4698, 153.0251), (-27.4705, 153.0260)),  # Brisbane CBD, ~120 m
        ((-27.4698, 153.0251), (-27.5000, 153.0000)),  # a few km
        ((10.0, 179.9995), (10.0, -179.9995)),  # across the antimeridian
        ((51.5, -0.12), (48.85, 2.35)),  # London - Paris
    ],
    ids=["120m", "km", "antimeridian", "london-paris"],
)
def test_haversine_matches_an_independent_formula(a, b):
    got = distance(np.array([a]), np.array([b]), kind="latlon")[0]
    assert got == pytest.approx(_great_circle_by_vectors(*a, *b), rel=1e-9, abs=1e-6)


def test_metres_euclidean_and_percent_and_frame():
    assert distance([[0, 0]], [[3, 4]], kind="metres")[0] == 5.0
    assert distance([10.0], [12.5], kind="percent")[0] == 2.5
    assert distance([1.0], [99.0], kind="percent", circular=True)[0] == pytest.approx(2.0)
    assert distance([1.0], [99.0], kind="percent")[0] == 98.0
    assert distance([7], [4], kind="frame")[0] == 3


# --------------------------------------------------------------------------- tolerance edges


@pytest.mark.parametrize(
    "kind, q, r, tol, expected",
    [
        ("metres", [[0.0, 0.0]], [[3.0, 4.0]], 5.0, True),  # exactly at the tolerance
        ("metres", [[0.0, 0.0]], [[3.0, 4.0]], 4.999, False),
        ("metres", [[0.0, 0.0]], [[3.0, 4.0]], 0.0, False),
        ("metres", [[1.0, 1.0]], [[1.0, 1.0]], 0.0, True),  # zero tolerance, same place
        ("percent", [10.3], [8.3], 2.0, True),  # 2.0000000000000018 in float64
        ("percent", [10.0], [12.0], 2.0, True),
        ("percent", [10.0], [12.01], 2.0, False),
        ("frame", [5], [8], 3, True),
        ("frame", [5], [9], 3, False),
        ("frame", [5], [2], 3, True),
    ],
    ids=[
        "m-edge",
        "m-inside-edge",
        "m-zero",
        "m-zero-same",
        "pct-float-edge",
        "pct-edge",
        "pct-out",
        "frame-edge",
        "frame-out",
        "frame-edge-below",
    ],
)
def test_exactly_at_the_tolerance_is_correct(kind, q, r, tol, expected):
    got = match_is_correct(q, r, np.array([0]), tolerance=tol, kind=kind)
    assert got.tolist() == [expected]


def test_latlon_edge_at_a_computed_distance():
    q = np.array([[-27.4698, 153.0251]])
    r = np.array([[-27.4702, 153.0258]])
    d = float(haversine_m(q, r)[0])
    assert match_is_correct(q, r, [0], tolerance=d, kind="latlon")[0]
    assert not match_is_correct(q, r, [0], tolerance=d * (1 - 1e-6), kind="latlon")[0]


def test_circular_percent_wraps_only_when_asked():
    q, r = [99.5], [0.5]
    assert match_is_correct(q, r, [0], tolerance=2.0, kind="percent", circular=True)[0]
    assert not match_is_correct(q, r, [0], tolerance=2.0, kind="percent")[0]


# --------------------------------------------------------------------------- gathering


def test_top1_and_topk_hand_case():
    refs = np.arange(10.0)  # metres along a line
    queries = np.array([0.2, 5.0, 9.9])
    matched = np.array([[0, 5, 9], [7, 4, 5], [2, 3, 4]])
    got = match_is_correct(queries, refs, matched, tolerance=1.0, kind="metres")
    assert got.tolist() == [[True, False, False], [False, True, True], [False, False, False]]
    top1 = match_is_correct(queries, refs, matched[:, 0], tolerance=1.0, kind="metres")
    assert top1.tolist() == [True, False, False]


def test_frame_kind_with_index_positions():
    nq = 6
    matched = np.array([0, 2, 2, 6, 4, 0])
    got = match_is_correct(np.arange(nq), np.arange(8), matched, tolerance=1, kind="frame")
    assert got.tolist() == [True, True, True, False, True, False]


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "kwargs, exc, words",
    [
        (dict(kind="miles"), ValueError, "kind"),
        (dict(tolerance=-1.0), ValueError, "tolerance"),
        (dict(tolerance=float("nan")), ValueError, "tolerance"),
        (dict(tolerance="70"), TypeError, "tolerance"),
        (dict(matched=np.array([0, 1])), ValueError, "rows"),
        (dict(matched=np.array([0, 1, 5])), ValueError, "outside"),
        (dict(matched=np.array([0, -1, 2])), ValueError, "outside"),
        (dict(matched=np.array([0.0, 1.0, 2.0])), TypeError, "integer"),
        (dict(queries=np.array([0.0, np.nan, 1.0])), ValueError, "not finite"),
        (dict(refs=np.zeros((0,))), ValueError, "empty"),
        (dict(queries=np.zeros((3, 2))), ValueError, "dimension"),
        (dict(circular=True, kind="metres"), ValueError, "circular"),
    ],
    ids=[
        "unknown-kind",
        "negative-tol",
        "nan-tol",
        "str-tol",
        "short-matched",
        "index-high",
        "index-negative",
        "float-matched",
        "nan-position",
        "empty-refs",
        "dim-mismatch",
        "circular-metres",
    ],
)
def test_validation(kwargs, exc, words):
    args = dict(
        queries=np.array([0.0, 1.0, 2.0]),
        refs=np.arange(4.0),
        matched=np.array([0, 1, 2]),
        tolerance=1.0,
        kind="metres",
        circular=False,
    )
    args.update(kwargs)
    with pytest.raises(exc, match=words):
        match_is_correct(
            args["queries"],
            args["refs"],
            args["matched"],
            tolerance=args["tolerance"],
            kind=args["kind"],
            circular=args["circular"],
        )


def test_latlon_validation():
    with pytest.raises(ValueError, match="2 column"):
        match_is_correct(np.zeros((2, 3)), np.zeros((2, 3)), [0, 1], tolerance=1, kind="latlon")
    with pytest.raises(ValueError, match="latitude"):
        match_is_correct([[95.0, 0.0]], [[0.0, 0.0]], [0], tolerance=1, kind="latlon")


def test_options_are_keyword_only():
    with pytest.raises(TypeError):
        match_is_correct([0.0], [0.0], [0], 1.0, "metres")  # type: ignore[misc]


# --------------------------------------------------------------------------- has_true_match


def _brute_has_match(q, r, tol, kind, circular=False):
    q2 = np.asarray(q, float).reshape(len(q), -1)
    r2 = np.asarray(r, float).reshape(len(r), -1)
    out = []
    for qi in q2:
        d = distance(np.repeat(qi[None], len(r2), 0), r2, kind=kind, circular=circular)
        out.append(bool(np.any(d <= tol * (1 + 1e-9))))
    return np.array(out)


def test_has_true_match_hand_case():
    refs = np.array([0.0, 10.0, 20.0])
    queries = np.array([1.0, 5.0, 15.0, 22.0, -2.0, -2.1])
    got = has_true_match(queries, refs, tolerance=2.0, kind="percent")
    assert got.tolist() == [True, False, False, True, True, False]


def test_has_true_match_circular():
    refs = np.array([1.0, 50.0])
    queries = np.array([99.5, 98.9, 52.0, 75.0])
    got = has_true_match(queries, refs, tolerance=2.0, kind="percent", circular=True)
    assert got.tolist() == [True, False, True, False]


@settings(max_examples=60, deadline=None)
@given(
    kind=st.sampled_from(["metres", "percent", "frame", "metres2", "latlon", "circular"]),
    nq=st.integers(1, 25),
    nr=st.integers(1, 40),
    tol=st.sampled_from([0.0, 0.5, 1.0, 3.0]),
    seed=st.integers(0, 2**31 - 1),
    work=st.sampled_from([1, 7, 1 << 22]),
)
def test_has_true_match_equals_brute_force(kind, nq, nr, tol, seed, work):
    rng = np.random.default_rng(seed)
    circular = kind == "circular"
    if kind == "metres2":
        q, r, kind = rng.integers(0, 8, (nq, 2)) * 1.0, rng.integers(0, 8, (nr, 2)) * 1.0, "metres"
    elif kind == "latlon":
        q = np.array([-27.47, 153.02]) + rng.normal(0, 1e-4, (nq, 2))
        r = np.array([-27.47, 153.02]) + rng.normal(0, 1e-4, (nr, 2))
        tol = tol * 10  # metres; points are ~10 m apart
    elif kind == "frame":
        q, r = rng.integers(0, 30, nq), rng.integers(0, 30, nr)
    else:
        q, r = rng.integers(0, 100, nq) * 1.0, rng.integers(0, 100, nr) * 1.0
        kind = "percent" if circular else kind
    got = has_true_match(q, r, tolerance=tol, kind=kind, circular=circular, work_size=work)
    np.testing.assert_array_equal(got, _brute_has_match(q, r, tol, kind, circular))


def test_correct_implies_has_true_match():
    rng = np.random.default_rng(0)
    refs = rng.uniform(0, 100, (200, 2))
    queries = rng.uniform(0, 100, (50, 2))
    matched = rng.integers(0, 200, (50, 5))
    correct = match_is_correct(queries, refs, matched, tolerance=8.0, kind="metres")
    has = has_true_match(queries, refs, tolerance=8.0, kind="metres")
    assert np.all(has[correct.any(axis=1)])


def test_has_true_match_beyond_the_nearest_along_the_sort_axis():
    # 200 distractors share the query's y (the sort axis) but lie 10 m away in x;
    # the true match is further along y: only the full band scan finds it.
    refs = np.array(
        [[0.0, y] for y in np.linspace(0, 500, 50)] + [[0.0, 250.4]] * 200 + [[10.0, 250.9]]
    )
    queries = np.array([[10.0, 250.4], [10.0, 100.0]])
    for work in (1, 5, 1 << 22):
        got = has_true_match(queries, refs, tolerance=0.6, kind="metres", work_size=work)
        assert got.tolist() == [True, False]


def test_chance_recall_at_1_by_hand_and_brute_force():
    from flash_jax.ground_truth import chance_recall_at_1

    # refs at 0..9 m, queries at 0 and 4.5 m, tolerance 1 m (edge inclusive):
    # query 0 -> refs 0, 1 (2 of 10); query 4.5 -> refs 4, 5 (2 of 10) -> 0.2
    refs, qs = np.arange(10.0), np.array([0.0, 4.5])
    assert chance_recall_at_1(qs, refs, tolerance=1.0, kind="metres") == pytest.approx(0.2)
    # circular percent: query 1 % within 2 of refs 99, 0, 1, 2, 3 of 0..99
    pct = np.arange(100.0)
    got = chance_recall_at_1([1.0], pct, tolerance=2.0, kind="percent", circular=True)
    assert got == pytest.approx(5 / 100)
    rng = np.random.default_rng(0)
    for kind, q, r in [
        ("metres", rng.uniform(0, 50, 40), rng.uniform(0, 50, 300)),
        ("metres", rng.uniform(0, 50, (40, 2)), rng.uniform(0, 50, (300, 2))),
        ("latlon", rng.uniform(-27.5, -27.4, (30, 2)), rng.uniform(-27.5, -27.4, (200, 2))),
        ("frame", rng.integers(0, 100, 40), rng.integers(0, 100, 300)),
    ]:
        n_r = len(r)
        idx = np.broadcast_to(np.arange(n_r), (len(q), n_r))
        want = match_is_correct(q, r, idx, tolerance=3.0 if kind != "latlon" else 500.0, kind=kind)
        tol = 3.0 if kind != "latlon" else 500.0
        got = chance_recall_at_1(q, r, tolerance=tol, kind=kind, work_size=1000)
        assert got == pytest.approx(want.mean()), kind
