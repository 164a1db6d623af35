"""The virtual camera: speed profiles, trajectory with jitter, and rendering.

The camera translates along the route at ``position_m(t)`` and looks at the
wall sideways; small yaw and pitch rotations shift the image horizontally and
vertically by ``focal_px * angle`` pixels (small-angle approximation). A view
is the route texture sampled bilinearly at a sub-pixel offset, mapped to log
intensity by the lin-log response ``L = log(gain * R**contrast + log_eps)``
where ``R`` is the wall reflectance and ``gain``/``contrast`` are the global
illumination of the traverse.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..checks import check_number
from .presets import SimPreset
from .world import Route

__all__ = ["SPEED_PROFILES", "Illumination", "Trajectory", "make_trajectory", "speed_at"]

#: Named speed profiles (multiples of the preset's nominal speed).
SPEED_PROFILES = ("constant", "stop", "varying")


@dataclass(frozen=True)
class Illumination:
    """Global illumination of a traverse.

    Attributes:
      gain: multiplies the wall intensity (an offset of ``log(gain)`` in log
        intensity where the response is logarithmic; dimmer scenes lose
        contrast in the dark parts through ``log_eps``).
      contrast: exponent on the reflectance (scene contrast; < 1 is flatter,
        e.g. overcast light).
    """

    gain: float = 1.0
    contrast: float = 1.0

    def __post_init__(self):
        check_number("illumination gain", self.gain, positive=True)
        check_number("illumination contrast", self.contrast, positive=True)

    @classmethod
    def coerce(cls, value) -> Illumination:
        """``None`` -> default, a number -> that gain, a dict -> fields."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            return cls(**value)
        if isinstance(value, int | float):
            return cls(gain=float(value))
        raise TypeError(
            f"illumination must be None, a gain, a dict or Illumination, got {type(value).__name__}"
        )


def _smooth_random(rng: np.random.Generator, t_s: np.ndarray, freqs_hz) -> np.ndarray:
    """Sum of sinusoids with random phases and amplitudes, unit RMS-ish."""
    out = np.zeros_like(t_s)
    freqs = np.asarray(freqs_hz, dtype=np.float64)
    amps = rng.uniform(0.5, 1.0, size=len(freqs))
    phases = rng.uniform(0, 2 * np.pi, size=len(freqs))
    for f, a, ph in zip(freqs, amps, phases, strict=True):
        out += a * np.sin(2 * np.pi * f * t_s + ph)
    return out * np.sqrt(2.0 / np.sum(amps**2))


def speed_at(profile, t_s: np.ndarray, *, duration_s: float, nominal: float, rng) -> np.ndarray:
    """Speed in m/s at times ``t_s`` (seconds from the traverse start).

    Args:
      profile: ``"constant"`` (nominal speed), ``"stop"`` (cruise at 1.15x,
        brake to a full stop for 15 % of the duration around 45 % of it,
        accelerate again), ``"varying"`` (smoothly between ~0.6x and 1.4x),
        a number (constant m/s), a callable ``f(t_s) -> m/s`` (vectorised), or
        an ``(k, 2)`` array of ``(t_s, m/s)`` knots, linearly interpolated.
      t_s: times, shape ``(n,)``.
      duration_s: traverse duration (the named profiles scale with it).
      nominal: the preset's nominal speed, m/s.
      rng: generator for the ``"varying"`` profile.

    Returns:
      float64 ``(n,)``, clipped at 0 (the camera never reverses).

    Raises:
      ValueError: an unknown name, a negative or non-finite speed, bad knots.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    if isinstance(profile, str):
        if profile == "constant":
            v = np.full_like(t_s, nominal)
        elif profile == "stop":
            ramp = min(0.5, 0.08 * duration_s)
            t_stop0, t_stop1 = 0.375 * duration_s, 0.525 * duration_s
            # 1 while cruising, 0 while stopped, cosine ramps of `ramp` s.
            down = np.clip((t_stop0 - t_s) / ramp, 0, 1)
            up = np.clip((t_s - t_stop1) / ramp, 0, 1)
            env = np.maximum(0.5 - 0.5 * np.cos(np.pi * down), 0.5 - 0.5 * np.cos(np.pi * up))
            v = 1.15 * nominal * env
        elif profile == "varying":
            v = nominal * (1.0 + 0.3 * _smooth_random(rng, t_s, [0.11, 0.23, 0.41]))
        else:
            raise ValueError(
                f"unknown speed profile {profile!r}; use one of {SPEED_PROFILES}, "
                "a speed in m/s, a callable or (t_s, m/s) knots"
            )
    elif isinstance(profile, int | float):
        v = np.full_like(t_s, float(profile))
    elif isinstance(profile, Callable):
        v = np.broadcast_to(np.asarray(profile(t_s), dtype=np.float64), t_s.shape).copy()
    else:
        knots = np.asarray(profile, dtype=np.float64)
        if knots.ndim != 2 or knots.shape[1] != 2 or len(knots) < 1:
            raise ValueError(f"speed knots must have shape (k, 2), got {knots.shape}")
        if np.any(np.diff(knots[:, 0]) <= 0):
            raise ValueError("speed knot times must increase strictly")
        v = np.interp(t_s, knots[:, 0], knots[:, 1])
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError("speed profile must be finite and non-negative")
    return np.maximum(v, 0.0)


@dataclass(frozen=True)
class Trajectory:
    """Camera state at each render step.

    Attributes:
      times_us: render times, float64 microseconds, ``(k,)``.
      position_m: route position (view centre), float64 ``(k,)``.
      yaw_px: horizontal image shift from yaw jitter, float64 ``(k,)``.
      pitch_px: vertical image shift from pitch jitter, float64 ``(k,)``.
    """

    times_us: np.ndarray
    position_m: np.ndarray
    yaw_px: np.ndarray
    pitch_px: np.ndarray


def make_trajectory(
    cfg: SimPreset,
    *,
    duration_s: float,
    speed_profile,
    start_m: float,
    rng: np.random.Generator,
) -> Trajectory:
    """Render times, positions (integrated speed) and jitter for a traverse."""
    n_steps = int(np.ceil(duration_s * cfg.render_hz)) + 1
    t_s = np.arange(n_steps, dtype=np.float64) / cfg.render_hz
    v = speed_at(speed_profile, t_s, duration_s=duration_s, nominal=cfg.speed_mps, rng=rng)
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t_s))])
    amp_px = np.deg2rad(cfg.jitter_deg) * cfg.focal_px
    # Vibration comes from motion: it fades out when the camera stops.
    scale = np.clip(v / cfg.speed_mps, 0, 1) if cfg.speed_mps > 0 else np.zeros_like(v)
    yaw = amp_px * scale * _smooth_random(rng, t_s, [0.7, 1.9, 4.3, 8.9])
    pitch = amp_px * scale * _smooth_random(rng, t_s, [0.9, 2.3, 5.1, 11.3])
    return Trajectory(times_us=t_s * 1e6, position_m=start_m + dist, yaw_px=yaw, pitch_px=pitch)


def log_texture(route: Route, illumination: Illumination) -> np.ndarray:
    """The route texture as log intensity under ``illumination`` (float32)."""
    cfg = route.preset
    refl = np.exp(route.log_reflectance * np.float32(illumination.contrast))
    return np.log(np.float32(illumination.gain) * refl + np.float32(cfg.log_eps))


def render_view(
    log_tex: np.ndarray, route: Route, position_m: float, yaw_px: float, pitch_px: float
) -> np.ndarray:
    """Log intensity seen at one camera state, float32 ``(height, width)``.

    Pixel ``(row v, column u)`` samples texture column ``margin_cols +
    position_m / texel_m + u + yaw_px`` and row ``margin_rows + v +
    pitch_px``, bilinearly; so route position ``p`` is the wall point seen by
    the central column when there is no yaw.
    """
    width, height = route.preset.sensor_size
    col = route.margin_cols + position_m / route.texel_m + yaw_px
    row = route.margin_rows + pitch_px
    c0, r0 = int(np.floor(col)), int(np.floor(row))
    fx, fy = np.float32(col - c0), np.float32(row - r0)
    a = log_tex[r0 : r0 + height + 1, c0 : c0 + width + 1]
    h = a[:, :-1] + fx * (a[:, 1:] - a[:, :-1])
    return h[:-1] + fy * (h[1:] - h[:-1])
