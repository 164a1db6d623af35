"""Benchmark: events -> binary, count and packed frames (not a test).

Builds ``--events`` random DAVIS346 events (fixed seed, uniform over the
sensor, at ``--rate`` events per millisecond, about the Brisbane-Event-VPR
rate) and times :func:`flash_jax.frames.binary_frames`,
:func:`~flash_jax.frames.count_frames` and :func:`~flash_jax.frames.packed_frames`
at 1 ms and 0.125 ms windows into 86x65 frames (median of ``--repeats`` runs).
Prints a markdown table and writes JSON to ``--out`` atomically.

    python experiments/frame_building.py --events 10000000 --out results/frame_building.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from flash_jax.atomic import atomic_path
from flash_jax.events import DAVIS346, make_events
from flash_jax.frames import DEFAULT_FRAME_SIZE, binary_frames, count_frames, packed_frames

BUILDERS = {
    "binary_frames": binary_frames,
    "count_frames": count_frames,
    "packed_frames": packed_frames,
}
WINDOWS = ("1ms", "0.125ms")


def random_events(n: int, rate_per_ms: float, seed: int) -> np.ndarray:
    """``n`` uniformly random DAVIS346 events at ``rate_per_ms`` events per ms."""
    rng = np.random.default_rng(seed)
    duration_us = max(1, round(n / rate_per_ms * 1000))
    t = np.sort(rng.integers(0, duration_us, n, dtype=np.int64))
    x = rng.integers(0, DAVIS346[0], n, dtype=np.uint16)
    y = rng.integers(0, DAVIS346[1], n, dtype=np.uint16)
    p = rng.integers(0, 2, n, dtype=np.int8)
    return make_events(t, x, y, p)


def time_builder(builder, events, window, repeats: int) -> tuple[list[float], tuple[int, ...]]:
    seconds = []
    shape: tuple[int, ...] = ()
    for _ in range(repeats):
        start = time.perf_counter()
        frames, _ = builder(events, window)
        seconds.append(time.perf_counter() - start)
        shape = tuple(int(s) for s in frames.shape)
        del frames
    return seconds, shape


def machine_info() -> dict:
    return {
        "cpu_count": os.cpu_count(),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
    }


def write_json_atomically(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--events", type=int, default=10_000_000, help="number of events")
    parser.add_argument("--out", type=Path, default=Path("results/frame_building.json"))
    parser.add_argument("--rate", type=float, default=810.0, help="events per millisecond")
    parser.add_argument("--repeats", type=int, default=3, help="runs per measurement (median)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    start = time.perf_counter()
    events = random_events(args.events, args.rate, args.seed)
    make_s = time.perf_counter() - start
    span_us = int(events["t"][-1] - events["t"][0]) + 1 if len(events) else 0

    rows = []
    for window in WINDOWS:
        for name, builder in BUILDERS.items():
            seconds, shape = time_builder(builder, events, window, args.repeats)
            median = statistics.median(seconds)
            rows.append(
                {
                    "builder": name,
                    "window": window,
                    "n_windows": shape[0],
                    "output_shape": list(shape),
                    "seconds": seconds,
                    "median_s": median,
                    "events_per_s": args.events / median if median > 0 else None,
                }
            )

    result = {
        "benchmark": "frame_building",
        "n_events": args.events,
        "rate_events_per_ms": args.rate,
        "span_us": span_us,
        "seed": args.seed,
        "repeats": args.repeats,
        "sensor_size": list(DAVIS346),
        "frame_size": list(DEFAULT_FRAME_SIZE),
        "make_events_s": make_s,
        "machine": machine_info(),
        "results": rows,
    }

    info = result["machine"]
    print(
        f"{args.events:,} events over {span_us / 1e6:.2f} s, {DEFAULT_FRAME_SIZE[0]}x"
        f"{DEFAULT_FRAME_SIZE[1]} frames; {info['cpu_count']} CPUs, numpy {info['numpy']}; "
        f"median of {args.repeats}\n"
    )
    print("| builder | window | windows | median s | M events/s |")
    print("|---|---|---:|---:|---:|")
    for row in rows:
        rate = row["events_per_s"] / 1e6 if row["events_per_s"] else float("nan")
        print(
            f"| {row['builder']} | {row['window']} | {row['n_windows']:,} | "
            f"{row['median_s']:.3f} | {rate:.1f} |"
        )
    write_json_atomically(args.out, result)
    print(f"\nwrote {args.out}")
    return result


if __name__ == "__main__":
    main()
