"""Peak RSS of building each index layout (dense, transposed, hybrid), each in a fresh process.

For every layout a child process (:func:`flash_jax.bench.memory.build_peak_rss`)
generates the workload database (``--n-ref`` packed 80x70 frames, 175 words,
700 bytes each, ~170 active pixels), builds the layout, awaits every array
of it and reads its own ``VmHWM``. Columns, in units of the packed size:

* ``index``: the index's own arrays (what a search needs);
* ``peak above resident``: the peak after the build less the resident size
  just before it (the layout, its build transients, JAX runtime and
  compilation);
* ``above DB peak``: the peak less the peak with the database alone (the
  figure of earlier runs; the generator's own transient, ~0.2 GB, hides part
  of the build's).

Output: a table on stdout, ``results/memory/layouts_<N>.json`` and ``.md``
(``--out``; atomic writes), with the load average at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import jax

from flash_jax.atomic import atomic_path
from flash_jax.bench.memory import LAYOUTS, build_peak_rss

RESULTS = Path(__file__).resolve().parents[1] / "results" / "memory"
GIB = 2**30


def _table(rows: list[dict]) -> str:
    lines = [
        "| layout | packed GiB | resident before GiB | peak GiB | index | peak above resident "
        "| above DB peak | build s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        packed = r["packed_bytes"]
        lines.append(
            f"| {r['layout']} | {packed / GIB:.2f} | {r['db_rss'] / GIB:.2f} | "
            f"{r['peak_rss'] / GIB:.2f} | {r['index_bytes'] / packed:.2f}x | "
            f"{r['peak_over_resident']:.2f}x | {r['excess_over_packed']:.2f}x | "
            f"{r['build_s']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n-ref", type=int, default=1_000_000)
    parser.add_argument("--density", type=int, default=170)
    parser.add_argument("--layouts", default=",".join(LAYOUTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    rows = []
    for layout in args.layouts.split(","):
        row = build_peak_rss(args.n_ref, layout.strip(), density=args.density, seed=args.seed)
        rows.append(row)
        peak, seconds = row["peak_rss"] / GIB, row["build_s"]
        print(f"{layout}: peak {peak:.2f} GiB in {seconds:.1f} s", flush=True)
    table = _table(rows)
    load = list(os.getloadavg())
    note = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, jax "
        f"{jax.__version__} CPU; load average (1, 5, 15 min) at the end "
        f"({load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f})."
    )
    print(table)
    print(note)
    args.out.mkdir(parents=True, exist_ok=True)
    power = len(str(args.n_ref)) - 1
    stem = f"layouts_1e{power}" if args.n_ref == 10**power else f"layouts_{args.n_ref}"
    with atomic_path(args.out / f"{stem}.json") as tmp:
        tmp.write_text(json.dumps({"rows": rows, "load_at_end": load, "note": note}, indent=1))
    with atomic_path(args.out / f"{stem}.md") as tmp:
        tmp.write_text(
            f"# Peak RSS of building each layout at N = {args.n_ref:,}\n\n"
            f"`python experiments/build_memory.py --n-ref {args.n_ref}`; {note}\n\n"
            f"{table}\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
