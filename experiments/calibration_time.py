"""Wall time of the layout choice's calibration in a cold process, compiling included (not a test).

Each case runs in a fresh Python process (nothing compiled yet) that first
initialises the JAX backend with a trivial program (a user's index build has
done that already) and then times one call:

* ``measured``: ``flash_jax.search.measured_model()``, the model a bare
  ``transposed_match`` uses when it needs one;
* ``hybrid N``: ``HybridIndex.model()`` of an index of N references built
  beforehand (not timed; ``flash_jax.bench.generate_frames(N, 27)``, 86x65
  frames), what its first ``layout="auto"`` search pays.

Prints a table and writes results/calibration/calibration_time.{json,md}
(atomically). It imports whichever ``flash_jax`` is on the path, so the same
script times the code before a change (run it from the old tree).

    python experiments/calibration_time.py                    # ~1 min with N = 1.3x10^6
    python experiments/calibration_time.py --sizes 100000 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import _common as common  # experiments/ is on sys.path when run as a script

RESULTS = Path(__file__).resolve().parent.parent / "results" / "calibration"
FRAME = (86, 65)


def child(case: str, n: int) -> None:
    """Run one case in this (fresh) process; print its JSON record on the last line."""
    import jax
    import jax.numpy as jnp

    from flash_jax.search import HybridIndex, measured_model

    jax.block_until_ready(jnp.ones(4) + 1)  # the backend, initialised as by any user code
    index = None
    if case == "hybrid":
        from flash_jax.bench import generate_frames

        refs, _ = generate_frames(n, 27, seed=0)
        index = HybridIndex.build(refs, frame_size=FRAME)
        jax.block_until_ready((index.dense.blocks, index.transposed.blocks))  # built, not queued
        del refs
    t0 = time.perf_counter()
    model = measured_model() if index is None else index.model()
    seconds = time.perf_counter() - t0
    print(json.dumps(dict(case=case, n_refs=n, seconds=seconds, model=repr(model))))


def markdown(meta, rows):
    lines = [
        "# Layout choice: calibration wall time in a cold process (compilation included)",
        "",
        f"Machine: {meta['machine']}, {meta['cpus']} CPUs, jax {meta['jax']}; flash_jax from "
        f"`{meta['flash_jax']}`; {meta['note']}",
        "",
        "| case | N | runs | min s | median s | max s |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        n = f"{r['n_refs']:,}" if r["case"] == "hybrid" else "-"
        lines.append(
            f"| {r['case']} | {n} | {len(r['seconds'])} | {min(r['seconds']):.3f} "
            f"| {sorted(r['seconds'])[len(r['seconds']) // 2]:.3f} | {max(r['seconds']):.3f} |"
        )
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[1_300_000])
    parser.add_argument("--repeats", type=int, default=3, help="cold processes per case")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--child", nargs=2, metavar=("CASE", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child[0], int(args.child[1]))
        return
    import jax

    import flash_jax

    cases = [("measured", 0)] + [("hybrid", n) for n in args.sizes]
    rows, loads = [], []
    for case, n in cases:
        seconds, models = [], []
        for _ in range(args.repeats):
            loads.append(os.getloadavg()[0])
            out = subprocess.run(
                [sys.executable, __file__, "--child", case, str(n)],
                check=True,
                capture_output=True,
                text=True,
            ).stdout
            record = json.loads(out.strip().splitlines()[-1])
            seconds.append(record["seconds"])
            models.append(record["model"])
            print(f"{case:>8} N={n:>9,}: {record['seconds']:.3f} s", flush=True)
        rows.append(dict(case=case, n_refs=n, seconds=seconds, models=models))
    meta = dict(
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        jax=jax.__version__,
        flash_jax=str(Path(flash_jax.__file__).resolve().parent.parent),
        note=(
            "one cold process per run; shared noisy machine, 1-minute load before the runs "
            f"{min(loads):.2f} .. {max(loads):.2f}, at end {os.getloadavg()}"
        ),
    )
    common.write_results(
        args.out, "calibration_time", dict(meta=meta, rows=rows), markdown(meta, rows)
    )
    print(markdown(meta, rows))
    print(f"wrote {args.out}/calibration_time.json, .md")


if __name__ == "__main__":
    main()
