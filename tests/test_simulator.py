"""Tests of the event-camera simulator (flash_jax.simulator)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flash_jax.simulator import (
    PRESETS,
    SIMULATOR_VERSION,
    Illumination,
    SimPreset,
    get_preset,
    load_synthetic,
    make_route,
    make_sensor,
    measure_rates,
    simulate_traverse,
    synthetic_pair,
)
from flash_jax.simulator.dvs import threshold_events

# A small camera: same physics, 48x36 pixels, fast to simulate.
TINY = SimPreset(name="tiny", sensor_size=(48, 36), route_length_m=4.0, hot_pixels=0)


def _quiet(**kw) -> SimPreset:
    """TINY without noise or hot pixels."""
    return replace(TINY, noise_rate_hz=0.0, hot_pixels=0, **kw)


@pytest.fixture(scope="module")
def tiny_route():
    return make_route(3, preset=TINY)


def test_static_camera_without_noise_gives_no_events():
    route = make_route(0, preset=_quiet())
    trav = simulate_traverse(route, speed_profile=0.0, duration_s=0.5, start_m=1.0)
    assert trav.events.size == 0
    assert trav.positions.values.min() == trav.positions.values.max() == 1.0


def test_faster_motion_gives_more_events():
    route = make_route(1, preset=_quiet(jitter_deg=0.0))
    counts = [
        simulate_traverse(route, speed_profile=v, duration_s=0.5, noise_scale=0).events.size
        for v in (0.25, 0.5, 1.5)
    ]
    assert 0 < counts[0] < counts[1] < counts[2], counts


@pytest.mark.parametrize(("step", "polarity"), [(0.6, 1), (-0.6, 0)], ids=["brighten", "darken"])
def test_polarity_follows_the_sign_of_the_change(step, polarity):
    cfg = _quiet(threshold_sigma=0.0, threshold=0.25, refractory_us=0.0)
    sensor = make_sensor(cfg)
    w, h = cfg.sensor_size
    base = np.zeros((h, w), np.float32)
    times = np.arange(10, dtype=np.float64) * 1000.0

    def render(i):
        return base + np.float32(step if i >= 5 else 0.0)

    t, pix, p = threshold_events(
        render, times, sensor, refractory_us=0.0, rng=np.random.default_rng(0)
    )
    assert t.size > 0
    assert np.all(p == polarity)
    # The reference starts within half a threshold of the first render, so a
    # 0.6 step is 0.475..0.725 away: 1 or 2 thresholds of 0.25, all inside
    # the step 4 -> 5.
    per_pixel = np.bincount(pix, minlength=w * h)
    assert set(np.unique(per_pixel).tolist()) == {1, 2}
    assert np.all((t >= 4000) & (t <= 5000))


def test_refractory_period_suppresses_bursts():
    cfg = _quiet(threshold_sigma=0.0)
    sensor = make_sensor(cfg)
    w, h = cfg.sensor_size
    times = np.array([0.0, 100.0])

    def render(i):
        return np.full((h, w), 1.2 * i, np.float32)

    def count(refractory_us):
        t, pix, p = threshold_events(
            render, times, sensor, refractory_us=refractory_us, rng=np.random.default_rng(0)
        )
        return np.bincount(pix, minlength=w * h)

    assert count(0.0).min() >= 4  # 1.2 / 0.25: several events per crossing
    assert count(1000.0).max() == 1


def test_deterministic_given_seed(tiny_route):
    kw = dict(duration_s=0.3, speed_profile="varying")
    a = simulate_traverse(tiny_route, seed=5, **kw)
    b = simulate_traverse(tiny_route, seed=5, **kw)
    c = simulate_traverse(tiny_route, seed=6, **kw)
    np.testing.assert_array_equal(a.events, b.events)
    np.testing.assert_array_equal(a.positions.values, b.positions.values)
    assert not np.array_equal(a.events, c.events)
    np.testing.assert_array_equal(
        make_route(3, preset=TINY).log_reflectance, tiny_route.log_reflectance
    )
    assert not np.array_equal(
        make_route(4, preset=TINY).log_reflectance, tiny_route.log_reflectance
    )


def test_events_sorted_within_range_and_ground_truth_exact(tiny_route):
    trav = simulate_traverse(tiny_route, duration_s=0.4, speed_profile=1.0, start_m=0.5)
    t = trav.events["t"]
    assert t.size > 0
    assert np.all(np.diff(t) >= 0)
    assert t[0] >= 0 and t[-1] <= 400_000
    assert trav.sensor_size == TINY.sensor_size
    pos = trav.positions
    assert pos.kind == "metres" and pos.values.shape == (len(pos.times_us), 1)
    np.testing.assert_allclose(pos.at([0.0, 200_000.0, 400_000.0])[:, 0], [0.5, 0.7, 0.9])
    assert trav.metadata["simulator_version"] == SIMULATOR_VERSION


def test_stop_profile_stands_still_and_noise_is_poisson():
    cfg = replace(TINY, noise_rate_hz=20.0, hot_pixels=2, hot_rate_hz=500.0)
    route = make_route(0, preset=cfg)
    trav = simulate_traverse(route, speed_profile="stop", duration_s=2.0)
    t_us = trav.positions.times_us
    stopped = (t_us > 0.8e6) & (t_us < 1.0e6)
    assert np.ptp(trav.positions.values[stopped]) == 0.0
    # While stopped only noise fires: background + hot pixels.
    n_pix = cfg.sensor_size[0] * cfg.sensor_size[1]
    expected = 0.2 * (n_pix * 20.0 + 2 * 500.0)
    got = np.count_nonzero((trav.events["t"] >= 0.8e6) & (trav.events["t"] < 1.0e6))
    assert abs(got - expected) < 5 * np.sqrt(expected)


def test_illumination_change_reduces_events(tiny_route):
    kw = dict(duration_s=0.3, noise_scale=0.0, seed=1)
    bright = simulate_traverse(tiny_route, **kw).events.size
    dim = simulate_traverse(
        tiny_route, illumination=Illumination(gain=0.2, contrast=0.8), **kw
    ).events.size
    assert 0 < dim < bright


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(duration_s=0.0), "duration_s"),
        (dict(duration_s=10.0), "route is"),
        (dict(speed_profile="warp"), "unknown speed profile"),
        (dict(speed_profile=-1.0), "non-negative"),
        (dict(preset="outdoor"), "preset"),
        (dict(noise_scale=-1.0), "noise_scale"),
        (dict(illumination=-2.0), "gain"),
    ],
    ids=[
        "zero-duration",
        "off-route",
        "bad-profile",
        "reverse",
        "preset-mismatch",
        "noise",
        "gain",
    ],
)
def test_invalid_inputs_raise(tiny_route, kwargs, message):
    with pytest.raises(ValueError, match=message):
        simulate_traverse(tiny_route, **{"duration_s": 0.1, **kwargs})


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="unknown simulator preset"):
        get_preset("underwater")
    with pytest.raises(ValueError, match="unknown synthetic traverse"):
        load_synthetic("indoor-sideways")
    with pytest.raises(ValueError, match="threshold"):
        SimPreset(name="bad", threshold=0.0)


def test_cache_round_trip_and_key(tmp_path, tiny_route):
    kw = dict(duration_s=0.2, speed_profile=[[0.0, 0.5], [0.2, 1.0]], cache_dir=tmp_path)
    first = simulate_traverse(tiny_route, **kw)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) == 2 and any(f.endswith(".h5") for f in files)
    again = simulate_traverse(tiny_route, **kw)
    assert "cache_file" in again.metadata
    np.testing.assert_array_equal(first.events, again.events)
    np.testing.assert_array_equal(first.positions.times_us, again.positions.times_us)
    np.testing.assert_array_equal(first.positions.values, again.positions.values)
    # Any changed parameter is a new cache entry, never a stale hit.
    other = simulate_traverse(tiny_route, **{**kw, "seed": 1})
    assert len(list(tmp_path.iterdir())) == 4
    assert not np.array_equal(other.events, first.events)
    with pytest.raises(ValueError, match="callable"):
        simulate_traverse(tiny_route, duration_s=0.1, speed_profile=np.sqrt, cache_dir=tmp_path)


def test_indoor_rate_near_the_papers_qcr_rate():
    trav = simulate_traverse(make_route(0, preset="indoor"), duration_s=1.0)
    row = measure_rates(trav, windows_ms=(1.0,))[0]
    assert row["paper_qcr"] == (226.58, 173.58)
    assert 150 < row["mean_events"] < 320, row
    assert row["mean_active_pixels"] < row["mean_events"]


def test_same_route_matches_better_than_a_different_route():
    from flash_jax.bits import pack_frames
    from flash_jax.frames import binary_frames
    from flash_jax.search import flash_match

    assert PRESETS["indoor"].sensor_size == (346, 260)
    ref, query = synthetic_pair(preset="indoor", duration_s=4.0)
    other = load_synthetic("indoor-other", duration_s=4.0)
    assert query.metadata["speed_profile"] == "stop"
    assert query.metadata["illumination"] != ref.metadata["illumination"]
    assert query.metadata["seed"] != ref.metadata["seed"]
    assert other.metadata["route"]["seed"] != ref.metadata["route"]["seed"]
    window_us, tol_m = 5000, 0.5

    def frames(trav):
        end = int(trav.positions.times_us[-1])
        f, starts = binary_frames(trav.events, window_us, t_start=0, t_end=end)
        return pack_frames(f), trav.positions.at(starts + window_us / 2)[:, 0]

    q_bits, q_pos = frames(query)
    recalls, chances = [], []
    for db in (ref, other):
        r_bits, r_pos = frames(db)
        idx, _ = flash_match(q_bits, r_bits, rac=True)
        recalls.append(np.mean(np.abs(r_pos[np.asarray(idx)] - q_pos) <= tol_m))
        chances.append(np.mean(np.abs(r_pos[None, :] - q_pos[:, None]) <= tol_m))
    same, different = recalls
    assert same > 0.6, recalls
    assert same > 2.5 * chances[0], (recalls, chances)
    assert different < 2 * chances[1], (recalls, chances)


def test_default_pair_is_long_enough_for_chance_below_2_percent():
    from flash_jax.simulator.presets import get_preset
    from flash_jax.simulator.traverses import DEFAULT_DURATION_S

    for preset, duration in DEFAULT_DURATION_S.items():
        route_m = get_preset(preset).speed_mps * duration  # the reference's constant speed
        # a uniformly random reference is within +-0.5 m of a query for ~1 m of the route
        assert 2 * 0.5 / route_m < 0.02, preset
