"""Synthetic traverses: the simulator's public entry points.

:func:`simulate_traverse` drives the virtual camera (:mod:`.camera`) along a
route (:mod:`.world`) and turns the renders into events (:mod:`.dvs`).
:func:`synthetic_pair` / :func:`load_synthetic` give the standard
reference/query traverses of one route (different speed profiles including a
stop, a global illumination change, different noise) plus a traverse of a
different route, optionally cached as the project's HDF5 event files.

Ground truth is exact: ``Positions(kind="metres")`` sampled at every render
step, values ``(k, 1)`` = route position of the view centre in metres.

Event rates: the ``indoor`` and ``outdoor`` presets are tuned towards the
paper's event statistics of QCR-Event-VPR and Brisbane-Event-VPR
(:data:`PAPER_EVENT_STATISTICS`: mean events and mean active 86x65 pixels per
window); :func:`measure_rates` measures a traverse's. The ``query`` traverses
have fewer events than ``ref`` (the stop, half the light). Measured rates and
generation times: ``experiments/results/simulator_rates/notes.md``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..checks import check_number, is_int
from ..events import make_events
from ..traverse import Positions, Traverse
from .camera import Illumination, log_texture, make_trajectory, render_view
from .dvs import make_sensor, noise_events, threshold_events
from .presets import SIMULATOR_VERSION, SimPreset, get_preset
from .world import Route, make_route

__all__ = [
    "DEFAULT_DURATION_S",
    "PAPER_EVENT_STATISTICS",
    "PAPER_WINDOWS_MS",
    "SYNTHETIC_TRAVERSES",
    "measure_rates",
    "load_synthetic",
    "simulate_traverse",
    "synthetic_pair",
]

#: Window sizes (ms) of the paper's event-statistics table.
PAPER_WINDOWS_MS = (0.015625, 0.03125, 0.0625, 0.125, 0.25, 0.5, 0.75, 1.0)

#: The paper's table: dataset -> window ms -> (mean events, mean active px).
PAPER_EVENT_STATISTICS = {
    "qcr": dict(
        zip(
            PAPER_WINDOWS_MS,
            [
                (3.50, 3.48),
                (7.08, 7.01),
                (14.16, 13.87),
                (28.32, 27.18),
                (56.64, 52.34),
                (113.29, 97.74),
                (169.93, 137.80),
                (226.58, 173.58),
            ],
            strict=True,
        )
    ),
    "brisbane": dict(
        zip(
            PAPER_WINDOWS_MS,
            [
                (12.65, 12.44),
                (25.31, 24.65),
                (50.62, 48.45),
                (100.66, 89.01),
                (202.48, 163.38),
                (404.95, 291.48),
                (607.43, 399.66),
                (809.90, 493.01),
            ],
            strict=True,
        )
    ),
}


def _resolve_route(route, preset) -> Route:
    if isinstance(route, Route):
        if preset is not None and get_preset(preset) != route.preset:
            raise ValueError(
                f"route was made with preset {route.preset.name!r} but preset="
                f"{getattr(preset, 'name', preset)!r} was asked for; make the route "
                "with the same preset"
            )
        return route
    if is_int(route):
        return make_route(int(route), preset="indoor" if preset is None else preset)
    raise TypeError(f"route must be a Route or an integer seed, got {type(route).__name__}")


def _profile_key(speed_profile):
    if isinstance(speed_profile, str | int | float):
        return speed_profile
    if isinstance(speed_profile, Callable):
        return None
    return np.asarray(speed_profile, dtype=np.float64).tolist()


def _cache_key(spec: dict, route: Route) -> str:
    h = hashlib.sha256(json.dumps(spec, sort_keys=True).encode())
    h.update(np.ascontiguousarray(route.log_reflectance).view(np.uint8))
    return h.hexdigest()


def simulate_traverse(
    route: Route | int,
    *,
    preset: str | SimPreset | None = None,
    speed_profile="constant",
    duration_s: float = 5.0,
    start_m: float = 0.0,
    illumination=None,
    noise_scale: float = 1.0,
    seed: int = 0,
    camera_seed: int = 0,
    name: str | None = None,
    cache_dir: str | os.PathLike | None = None,
) -> Traverse:
    """Record a synthetic traverse of ``route``.

    Args:
      route: a :class:`~flash_jax.simulator.Route`, or an integer route seed
        (the route is then made with ``preset``).
      preset: ``"indoor"``, ``"outdoor"`` or a :class:`SimPreset`; must match
        the route's preset (default: the route's).
      speed_profile: see :func:`~flash_jax.simulator.camera.speed_at`:
        ``"constant"``, ``"stop"``, ``"varying"``, m/s, a callable of time
        in seconds, or ``(t_s, m/s)`` knots.
      duration_s: length of the recording, seconds.
      start_m: route position at ``t = 0``, metres.
      illumination: ``None``, a gain, a dict or an
        :class:`~flash_jax.simulator.Illumination`.
      noise_scale: multiplies the background-activity rate (0 = none; hot
        pixels are governed by the preset's ``hot_rate_hz``).
      seed: the traverse's randomness (jitter, noise, initial pixel levels).
      camera_seed: the sensor's fixed pattern (thresholds, hot pixels); keep
        it equal across traverses recorded "with the same camera".
      name: traverse name (default derived from the parameters).
      cache_dir: if given, the traverse is stored there as an HDF5 event file
        plus a ``.positions.npz`` sidecar and reused when every parameter,
        the route texture and the simulator version are unchanged.

    Returns:
      A :class:`~flash_jax.Traverse`: events sorted by time (µs from 0),
      ``sensor_size`` of the preset, ``Positions(kind="metres")`` ``(k, 1)``
      at every render step, and the parameters in ``metadata``.

    Raises:
      ValueError: non-positive duration, negative noise, a trajectory leaving
        the route, a preset mismatch, or caching a callable speed profile.
    """
    route = _resolve_route(route, preset)
    cfg = route.preset
    duration_s = check_number("duration_s", duration_s, positive=True)
    check_number("noise_scale", noise_scale, minimum=0)
    illum = Illumination.coerce(illumination)
    spec = {
        "simulator_version": SIMULATOR_VERSION,
        "route": route.key(),
        "speed_profile": _profile_key(speed_profile),
        "duration_s": duration_s,
        "start_m": float(start_m),
        "illumination": {"gain": illum.gain, "contrast": illum.contrast},
        "noise_scale": float(noise_scale),
        "seed": int(seed),
        "camera_seed": int(camera_seed),
    }
    if name is None:
        name = f"synthetic-{cfg.name}-route{route.seed}-seed{int(seed)}"
    if cache_dir is not None:
        if spec["speed_profile"] is None:
            raise ValueError("a callable speed profile cannot be cached; pass (t_s, m/s) knots")
        return _cached(Path(cache_dir), name, spec, route, lambda: _simulate(route, spec, name))
    return _simulate(route, spec, name, speed_profile=speed_profile)


def _simulate(route: Route, spec: dict, name: str, speed_profile=None) -> Traverse:
    cfg = route.preset
    width, height = cfg.sensor_size
    if speed_profile is None:
        speed_profile = spec["speed_profile"]
        if isinstance(speed_profile, list):
            speed_profile = np.asarray(speed_profile)
    rng = np.random.default_rng(np.random.SeedSequence([spec["seed"], 0x7A5]))
    traj = make_trajectory(
        cfg,
        duration_s=spec["duration_s"],
        speed_profile=speed_profile,
        start_m=spec["start_m"],
        rng=rng,
    )
    lo, hi = float(traj.position_m.min()), float(traj.position_m.max())
    if lo < 0 or hi > route.length_m:
        raise ValueError(
            f"the trajectory spans {lo:.2f}..{hi:.2f} m but the route is "
            f"0..{route.length_m:.2f} m long; shorten duration_s or make a longer route"
        )
    illum = Illumination(**spec["illumination"])
    log_tex = log_texture(route, illum)

    def render(i: int) -> np.ndarray:
        return render_view(log_tex, route, traj.position_m[i], traj.yaw_px[i], traj.pitch_px[i])

    sensor = make_sensor(cfg, camera_seed=spec["camera_seed"])
    t_s, pix_s, p_s = threshold_events(
        render, traj.times_us, sensor, refractory_us=cfg.refractory_us, rng=rng
    )
    t_n, pix_n, p_n = noise_events(
        sensor,
        t0_us=0.0,
        t1_us=float(traj.times_us[-1]),
        noise_scale=spec["noise_scale"],
        hot_rate_hz=cfg.hot_rate_hz,
        rng=rng,
    )
    t = np.concatenate([t_s, t_n])
    pix = np.concatenate([pix_s, pix_n])
    p = np.concatenate([p_s, p_n])
    order = np.argsort(t, kind="stable")
    t, pix, p = t[order], pix[order], p[order]
    events = make_events(t, pix % width, pix // width, p, sensor_size=(width, height))
    positions = Positions(times_us=traj.times_us, values=traj.position_m[:, None], kind="metres")
    metadata = {
        "source": "flash_jax.simulator",
        **spec,
        "preset": cfg.name,
        "n_signal_events": int(t_s.size),
        "n_noise_events": int(t_n.size),
    }
    return Traverse(
        name=name,
        events=events,
        sensor_size=(width, height),
        positions=positions,
        metadata=metadata,
    )


def _cached(cache_dir: Path, name: str, spec: dict, route: Route, make) -> Traverse:
    from ..readers import load_events, save_events

    key = _cache_key(spec, route)
    stem = cache_dir / f"{name}-{key[:16]}"
    h5, side = stem.with_suffix(".h5"), stem.with_suffix(".positions.npz")
    if h5.exists() and side.exists():
        with np.load(side, allow_pickle=False) as z:
            stored_key = str(z["key"])
            times, values = z["times_us"], z["values"]
            metadata = json.loads(str(z["metadata"]))
            sensor_size = tuple(int(v) for v in z["sensor_size"])
        if stored_key == key:
            loaded = load_events(h5)
            events = getattr(loaded, "events", loaded)
            return Traverse(
                name=name,
                events=events,
                sensor_size=sensor_size,
                positions=Positions(times_us=times, values=values, kind="metres"),
                metadata={**metadata, "cache_file": str(h5)},
            )
    trav = make()
    cache_dir.mkdir(parents=True, exist_ok=True)
    save_events(  # atomic
        h5, trav.events, sensor_size=trav.sensor_size, attrs={"simulator_key": key, "name": name}
    )
    with atomic_path(side) as tmp, open(tmp, "wb") as fh:  # written last: marks the pair complete
        np.savez(
            fh,
            key=np.array(key),
            times_us=trav.positions.times_us,
            values=trav.positions.values,
            metadata=np.array(json.dumps(trav.metadata)),
            sensor_size=np.array(trav.sensor_size),
        )
    return trav


#: Standard synthetic traverses: name -> (preset, role). ``ref`` = constant
#: speed, nominal light; ``query`` = same route, a stop, half the light and
#: lower contrast, 1.5x noise, other seed; ``other`` = a different route.
SYNTHETIC_TRAVERSES = {
    f"{preset}-{role}": (preset, role)
    for preset in ("indoor", "outdoor")
    for role in ("ref", "query", "other")
}

#: Default recording lengths: long enough that a uniformly random answer is right
#: for < 2 % of the queries at the 0.5 m tolerance (60 m indoor at 1 m/s: ~1.7 %;
#: 60 m outdoor at 12 m/s: ~1.7 %). Pass ``duration_s`` for short test traverses.
DEFAULT_DURATION_S = {"indoor": 60.0, "outdoor": 5.0}


def _route_length_m(preset: str, duration_s: float) -> float | None:
    """A route long enough for the fastest named profile (1.4x nominal), or None (default)."""
    cfg = get_preset(preset)
    need = 1.5 * cfg.speed_mps * duration_s + 1.0
    return need if need > cfg.route_length_m else None


def _role_kwargs(role: str, seed: int) -> dict:
    if role == "ref":
        return dict(speed_profile="constant", illumination=None, noise_scale=1.0, seed=2 * seed)
    if role == "query":
        return dict(
            speed_profile="stop",
            illumination=Illumination(gain=0.5, contrast=0.85),
            noise_scale=1.5,
            seed=2 * seed + 1,
        )
    if role == "other":
        return dict(speed_profile="varying", illumination=None, noise_scale=1.0, seed=2 * seed)
    raise ValueError(f"unknown role {role!r}")


def load_synthetic(
    name: str,
    *,
    cache_dir: str | os.PathLike | None = None,
    duration_s: float | None = None,
    route_seed: int = 0,
    seed: int = 0,
) -> Traverse:
    """One of the standard synthetic traverses (:data:`SYNTHETIC_TRAVERSES`).

    Args:
      name: ``"<preset>-<role>"``, preset ``indoor``/``outdoor``, role
        ``ref``, ``query`` (same route) or ``other`` (route ``route_seed +
        1``).
      cache_dir: where to cache/reuse the HDF5 files (None: no caching).
      duration_s: recording length (default :data:`DEFAULT_DURATION_S`: 60 s
        indoor, 5 s outdoor). Routes are the preset's length (40 m indoor,
        300 m outdoor) or, for longer recordings, 1.5 x nominal speed x
        duration + 1 m.
      route_seed: seed of the route shared by ``ref`` and ``query``.
      seed: traverse seed (ref and query derive different noise from it).

    Returns:
      The :class:`~flash_jax.Traverse`, named ``synthetic-<name>``.

    Raises:
      ValueError: unknown name.
    """
    if name not in SYNTHETIC_TRAVERSES:
        raise ValueError(
            f"unknown synthetic traverse {name!r}; choose one of {sorted(SYNTHETIC_TRAVERSES)}"
        )
    preset, role = SYNTHETIC_TRAVERSES[name]
    duration_s = DEFAULT_DURATION_S[preset] if duration_s is None else duration_s
    rseed = int(route_seed) + (1 if role == "other" else 0)
    return simulate_traverse(
        make_route(rseed, preset=preset, length_m=_route_length_m(preset, float(duration_s))),
        duration_s=duration_s,
        name=f"synthetic-{name}",
        cache_dir=cache_dir,
        **_role_kwargs(role, int(seed)),
    )


def synthetic_pair(
    *,
    preset: str = "indoor",
    cache_dir: str | os.PathLike | None = None,
    duration_s: float | None = None,
    route_seed: int = 0,
    seed: int = 0,
) -> tuple[Traverse, Traverse]:
    """Reference and query traverses of the same route.

    See :func:`load_synthetic` (roles ``ref`` and ``query``) for the
    arguments; a traverse of a different route is
    ``load_synthetic(f"{preset}-other", ...)``.

    Returns:
      ``(reference, query)``.
    """
    kw = dict(cache_dir=cache_dir, duration_s=duration_s, route_seed=route_seed, seed=seed)
    return load_synthetic(f"{preset}-ref", **kw), load_synthetic(f"{preset}-query", **kw)


def measure_rates(
    traverse: Traverse, *, windows_ms=PAPER_WINDOWS_MS, frame_size=(86, 65)
) -> list[dict]:
    """Event statistics of a traverse, beside the paper's numbers.

    A thin wrapper of :func:`flash_jax.metrics.event_statistics` over the
    traverse's whole span (``[0, last render time)``).

    Args:
      traverse: e.g. from :func:`simulate_traverse`.
      windows_ms: window durations, milliseconds.
      frame_size: ``(width, height)`` of the downsampled frames.

    Returns:
      One dict per window: ``window_ms``, ``mean_events``,
      ``mean_active_pixels`` (per window), ``events_per_ms``, and
      ``paper_qcr``/``paper_brisbane`` = ``(events, active)`` of the paper's event statistics
      table where the window is one of :data:`PAPER_WINDOWS_MS`.
    """
    from ..metrics import event_statistics

    t_end = int(traverse.positions.times_us[-1])
    rows = event_statistics(
        traverse.events,
        [w * 1000 for w in windows_ms],
        sensor_size=traverse.sensor_size,
        frame_size=frame_size,
        t_start=0,
        t_end=t_end,
    )
    out = []
    for w_ms, row in zip(windows_ms, rows, strict=True):
        out.append(
            {
                "window_ms": float(w_ms),
                "mean_events": row["mean_events"],
                "mean_active_pixels": row["mean_active_pixels"],
                "events_per_ms": (
                    None if row["mean_events"] is None else row["mean_events"] / float(w_ms)
                ),
                "paper_qcr": PAPER_EVENT_STATISTICS["qcr"].get(float(w_ms)),
                "paper_brisbane": PAPER_EVENT_STATISTICS["brisbane"].get(float(w_ms)),
            }
        )
    return out
