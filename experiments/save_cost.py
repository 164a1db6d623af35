"""What writing HDF5 through :func:`flash_jax.atomic.atomic_hdf5` costs (not a test).

``atomic_hdf5`` gives HDF5 a Python file object (h5py's ``fileobj`` driver)
that never reports a failed write, so a full disk cannot leave HDF5 objects
behind. This script saves one random database of ``--n-refs`` 86x65
references with ``ReferenceDatabase.save`` (the sink) and writes the same
layout with h5py's default ``sec2`` driver straight to a temporary path (the
way ``save`` wrote before, inside ``atomic_path``, whose fsync both pay),
alternating, and reports the p50 of ``--runs`` each and their ratio.

    python experiments/save_cost.py [--n-refs 200000] [--runs 5] [--out DIR]

Writes ``results/save_cost/save_cost.{json,md}`` (atomically).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import _common as common  # experiments/ is on sys.path when run as a script
import h5py
import integrity_cost
import numpy as np

from flash_jax.atomic import atomic_path


def _plain_write(db, path: Path) -> None:
    """The layout of ``save`` (checksums, chunks) through the sec2 driver, in an
    :func:`~flash_jax.atomic.atomic_path` (its fsync included) as ``save`` wrote before."""
    rows = max(1, min(len(db), (1 << 20) // (4 * db.config.n_words)))
    with atomic_path(path) as tmp, h5py.File(tmp, "w", libver=("v108", "latest")) as f:
        f.attrs["n_frames"] = len(db)
        for name, data in (("packed", db.packed), ("popcounts", db.popcounts)):
            f.create_dataset(
                name,
                data=data,
                chunks=(rows, *data.shape[1:]),
                maxshape=(None, *data.shape[1:]),
                fletcher32=True,
            )
        f.create_dataset(
            "times_us", data=db.times_us, chunks=(rows,), maxshape=(None,), fletcher32=True
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-refs", type=int, default=200_000)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--out", default=None, help="output folder (default results/save_cost/)")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else common.RESULTS / "save_cost"
    db = integrity_cost._random_db(args.n_refs, 0)
    times = {"save (atomic_hdf5 sink)": [], "plain h5py write (sec2)": []}
    load = os.getloadavg()
    with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as name:
        tmp = Path(name)
        for _ in range(args.runs):
            for label, write in (
                ("save (atomic_hdf5 sink)", lambda: db.save(tmp / "a.h5")),
                ("plain h5py write (sec2)", lambda: _plain_write(db, tmp / "b.h5")),
            ):
                t0 = time.perf_counter()
                write()
                times[label].append(time.perf_counter() - t0)
        size = (tmp / "a.h5").stat().st_size
    rows = [{"write": k, "p50_s": float(np.median(v)), "runs": v} for k, v in times.items()]
    ratio = rows[0]["p50_s"] / rows[1]["p50_s"]
    for r in rows:
        print(f"{r['write']:26s} p50 {r['p50_s']:.3f} s")
    print(f"ratio {ratio:.2f}x, file {size / 1e6:.0f} MB")
    text = "\n".join(
        [
            "# HDF5 writes through the atomic_hdf5 sink against a plain sec2 write",
            "",
            f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {load[0]:.1f} at "
            f"the start (a shared machine); {args.n_refs:,} references of 86x65 "
            f"({size / 1e6:.0f} MB file), p50 of {args.runs} alternating runs.",
            "",
            "| write | p50 (s) |",
            "|---|---:|",
            *(f"| {r['write']} | {r['p50_s']:.3f} |" for r in rows),
            "",
            f"Ratio sink / plain: {ratio:.2f}x (both in `atomic_path`, fsync included; `save` "
            "also checks the metadata and computes the attribute digest).",
            "",
        ]
    )
    record = {
        "meta": vars(args) | {"load_average": load, "file_bytes": size},
        "rows": rows,
        "ratio": ratio,
    }
    common.write_results(out, "save_cost", record, text)
    return 0


if __name__ == "__main__":
    main()
