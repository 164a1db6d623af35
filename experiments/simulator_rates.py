"""Event statistics of the synthetic presets against the paper's table.

Simulates the standard ``indoor-ref`` and ``outdoor-ref`` traverses (route
seed 0), prints mean events / active 86x65 pixels per window next to the
paper's QCR / Brisbane numbers (its event statistics table), the generation time of
each traverse, and writes everything as JSON.

Usage::

    python experiments/simulator_rates.py [--out simulator_rates.json] [--duration 5]
"""

from __future__ import annotations

import argparse
import json
import time

from flash_jax.simulator import SIMULATOR_VERSION, load_synthetic, measure_rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="simulator_rates.json")
    parser.add_argument("--duration", type=float, default=None, help="seconds per traverse")
    args = parser.parse_args()
    result = {"simulator_version": SIMULATOR_VERSION, "presets": {}}
    for preset, paper in (("indoor", "paper_qcr"), ("outdoor", "paper_brisbane")):
        t0 = time.perf_counter()
        trav = load_synthetic(f"{preset}-ref", duration_s=args.duration)
        seconds = time.perf_counter() - t0
        rows = measure_rates(trav)
        duration = trav.positions.times_us[-1] / 1e6
        result["presets"][preset] = {
            "duration_s": duration,
            "generation_s": seconds,
            "n_events": int(trav.events.size),
            "rows": rows,
        }
        print(
            f"\n{preset}: {duration:.1f} s simulated in {seconds:.1f} s, {trav.events.size} events"
        )
        print(f"{'window ms':>10} {'events':>9} {'active':>9} {'paper ev':>9} {'paper act':>9}")
        for r in rows:
            pe, pa = r[paper]
            print(
                f"{r['window_ms']:>10.4f} {r['mean_events']:>9.2f} "
                f"{r['mean_active_pixels']:>9.2f} {pe:>9.2f} {pa:>9.2f}"
            )
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=2)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
