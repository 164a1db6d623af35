"""The DVS pixel model: log-intensity threshold crossings plus sensor noise.

Each pixel remembers the log intensity ``L_ref`` at its last event. Between
two render steps ``(t0, L0) -> (t1, L1)`` the pixel's log intensity is taken
to change linearly; every time it crosses ``L_ref + k * C_on`` (ON) or
``L_ref - k * C_off`` (OFF), ``k = 1, 2, ...``, an event is emitted at the
linearly interpolated crossing time, rounded to the microsecond, and
``L_ref`` moves to the crossed level (so a change of several thresholds gives
several events). ``C_on``/``C_off`` are fixed per pixel, normally distributed
around the preset's threshold. A pixel emits no event within
``refractory_us`` of its previous one; crossings in that time are lost but
``L_ref`` still follows them (the memorised level tracks the signal).

Noise: background activity is a Poisson process per pixel (rates spread
log-normally around the preset's mean, random polarity) plus a few hot pixels
firing at a high rate; both are independent of the scene.

Pixel indices are flat row-major, ``index = y * width + x``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .presets import SimPreset

__all__ = ["SensorPixels", "make_sensor", "noise_events", "threshold_events"]


@dataclass(frozen=True, eq=False)
class SensorPixels:
    """Fixed properties of one physical sensor (the same across traverses).

    Attributes:
      width, height: sensor size in pixels.
      c_on, c_off: per-pixel contrast thresholds, float32 ``(height*width,)``.
      noise_rate_hz: per-pixel background-activity rate, float64 ``(h*w,)``.
      hot: flat indices of the hot pixels, int64 ``(n_hot,)``.
    """

    width: int
    height: int
    c_on: np.ndarray
    c_off: np.ndarray
    noise_rate_hz: np.ndarray
    hot: np.ndarray


def make_sensor(cfg: SimPreset, *, camera_seed: int = 0) -> SensorPixels:
    """Draw the per-pixel thresholds, noise rates and hot pixels of a camera."""
    width, height = cfg.sensor_size
    n = width * height
    rng = np.random.default_rng(np.random.SeedSequence([int(camera_seed), 0xCA3]))
    floor = 0.25 * cfg.threshold
    c_on = np.maximum(rng.normal(cfg.threshold, cfg.threshold_sigma, n), floor)
    c_off = np.maximum(rng.normal(cfg.threshold, cfg.threshold_sigma, n), floor)
    spread = rng.lognormal(0.0, 0.5, n)
    rate = cfg.noise_rate_hz * spread / spread.mean()
    n_hot = min(int(cfg.hot_pixels), n)
    hot = np.sort(rng.choice(n, size=n_hot, replace=False)).astype(np.int64)
    return SensorPixels(
        width=width,
        height=height,
        c_on=c_on.astype(np.float32),
        c_off=c_off.astype(np.float32),
        noise_rate_hz=rate,
        hot=hot,
    )


def threshold_events(
    render: Callable[[int], np.ndarray],
    times_us: np.ndarray,
    sensor: SensorPixels,
    *,
    refractory_us: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Events of the threshold-crossing model over a sequence of renders.

    Args:
      render: ``render(i)`` returns the log intensity at ``times_us[i]``,
        float32 ``(height, width)``.
      times_us: render times, float64 microseconds, ``(k,)`` increasing.
      sensor: the camera's pixels (:func:`make_sensor`).
      refractory_us: minimum time between two events of one pixel.
      rng: draws each pixel's initial reference level, uniform within half a
        threshold of the first render (so no event fires without a change).

    Returns:
      ``(t_us int64, pixel int64, p int8)``, each ``(n,)``, grouped by render
      step (not sorted within a step).
    """
    c_on, c_off = sensor.c_on, sensor.c_off
    neg_c_off = -c_off
    l_prev = np.asarray(render(0), dtype=np.float32).ravel().copy()
    u = rng.uniform(-0.5, 0.5, l_prev.size).astype(np.float32)
    l_ref = l_prev + u * np.where(u > 0, c_off, c_on)
    last_t = np.full(l_prev.size, -np.inf)
    out_t, out_pix, out_p = [], [], []
    refr = float(refractory_us)
    for i in range(1, len(times_us)):
        t0, t1 = float(times_us[i - 1]), float(times_us[i])
        l_new = np.asarray(render(i), dtype=np.float32).ravel()
        d = l_new - l_ref
        idx = np.flatnonzero((d > c_on) | (d < neg_c_off))
        if idx.size:
            di = d[idx]
            on = di > 0
            c = np.where(on, c_on[idx], c_off[idx])
            n = np.floor(np.abs(di) / c).astype(np.int64)
            n = np.maximum(n, 1)
            sign = np.where(on, np.float32(1), np.float32(-1))
            lp = l_prev[idx]
            slope = l_new[idx] - lp  # log change per step, same sign as the crossings
            lr = l_ref[idx]
            l_ref[idx] = lr + sign * n * c
            # Time of the first crossing and spacing between crossings (us).
            with np.errstate(divide="ignore", invalid="ignore"):
                frac1 = np.where(slope != 0, (lr + sign * c - lp) / slope, 1.0)
                spacing = np.where(slope != 0, (t1 - t0) * c / np.abs(slope), 0.0)
            t_first = t0 + np.clip(frac1, 0.0, 1.0) * (t1 - t0)
            # Refractory: first allowed crossing k0 (1-based), then every m-th.
            wait = last_t[idx] + refr - t_first
            with np.errstate(divide="ignore", invalid="ignore"):
                k0 = np.where(wait > 0, 1 + np.ceil(wait / spacing), 1)
                m = np.where(spacing > 0, np.maximum(np.ceil(refr / spacing), 1), n + 1)
            k0 = np.where(np.isfinite(k0), k0, n + 1).astype(np.int64)
            m = np.where(np.isfinite(m), m, n + 1).astype(np.int64)
            n_keep = np.where(k0 <= n, (n - k0) // m + 1, 0)
            if n_keep.sum():
                rep = np.repeat(np.arange(idx.size), n_keep)
                j = np.arange(rep.size) - np.repeat(np.cumsum(n_keep) - n_keep, n_keep)
                k = k0[rep] + j * m[rep]
                t = t_first[rep] + (k - 1) * spacing[rep]
                t = np.minimum(t, t1)
                out_t.append(np.rint(t).astype(np.int64))
                out_pix.append(idx[rep])
                out_p.append(on[rep].astype(np.int8))
                fired = n_keep > 0
                k_last = k0 + (n_keep - 1) * m
                last_t[idx[fired]] = (t_first + (k_last - 1) * spacing)[fired]
        l_prev = l_new
    if not out_t:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy(), np.zeros(0, dtype=np.int8)
    return np.concatenate(out_t), np.concatenate(out_pix), np.concatenate(out_p)


def noise_events(
    sensor: SensorPixels,
    *,
    t0_us: float,
    t1_us: float,
    noise_scale: float,
    hot_rate_hz: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Background activity and hot-pixel events in ``[t0_us, t1_us)``.

    Args:
      sensor: the camera's pixels; ``sensor.noise_rate_hz`` are the rates.
      t0_us, t1_us: time range, microseconds.
      noise_scale: multiplies every background rate (0 disables it).
      hot_rate_hz: rate of each hot pixel (0 disables them).
      rng: the noise realisation.

    Returns:
      ``(t_us int64, pixel int64, p int8)``, unsorted.
    """
    duration_s = max(t1_us - t0_us, 0.0) * 1e-6
    rates = sensor.noise_rate_hz * float(noise_scale)
    total = rates.sum()
    n_bg = int(rng.poisson(total * duration_s)) if total > 0 else 0
    pix_bg = rng.choice(rates.size, size=n_bg, p=rates / total) if n_bg else np.zeros(0, int)
    n_hot = rng.poisson(hot_rate_hz * duration_s, size=sensor.hot.size) if hot_rate_hz > 0 else 0
    pix_hot = np.repeat(sensor.hot, n_hot)
    pix = np.concatenate([pix_bg, pix_hot]).astype(np.int64)
    t = rng.uniform(t0_us, t1_us, size=pix.size) if pix.size else np.zeros(0)
    t = np.minimum(np.floor(t), np.ceil(t1_us) - 1).astype(np.int64)
    p = rng.integers(0, 2, size=pix.size).astype(np.int8)
    return t, pix, p
