"""What the integrity checks of saved databases cost at load time (not a test).

Issue 15. `ReferenceDatabase.save` writes every dataset with HDF5's
Fletcher-32 filter (checked on every chunk read) and a SHA-256 digest of the
attributes; `ReferenceDatabase.load` verifies both, plus the popcounts
against the frames (that check predates the checksums). This script saves
one random database of `--n-refs` 86x65 references (~12 % of bits set, as
sparse 0.125 ms frames) twice -- as `save` writes it, and in the same layout
without the filter and the digest (a file written before checksums) -- and
times, p50 over `--runs` loads each (after one warm-up load, so both read
from the page cache):

* `load` of the checksummed file and of the plain one (the full load:
  attribute checks, reads, popcount check, construction);
* the raw read of `packed` alone, with and without the filter (what
  Fletcher-32 adds to the bytes read).

    python experiments/integrity_cost.py                # ~1 minute on 2 cores

Writes results/integrity_cost/integrity_cost.{json,md} (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

import flash_jax as fj
from flash_jax.atomic import atomic_path

RESULTS = Path(__file__).resolve().parent.parent / "results" / "integrity_cost"


def _random_db(n: int, seed: int) -> fj.ReferenceDatabase:
    rng = np.random.default_rng(seed)
    words = fj.n_words((86, 65))

    def draw():
        return rng.integers(0, 2**32, size=(n, words), dtype=np.uint32)

    packed = draw() & draw() & draw()  # each bit set with probability 1/8
    packed[:, -1] &= np.uint32((1 << (86 * 65 - 32 * (words - 1))) - 1)  # zero padding bits
    return fj.ReferenceDatabase(
        packed=packed,
        popcounts=fj.popcount(packed),
        times_us=np.arange(n) * 125.0,
        config=fj.FrameConfig(window_us=125),
    )


def save_without_checksums(db: fj.ReferenceDatabase, path: Path) -> None:
    """The layout of format version 1 as written before checksums (no filter, no digest).

    Also the tests' writer of such old files.
    """
    c = db.config
    with h5py.File(path, "w") as f:
        f.attrs.update(
            format="flash_jax.reference_database",
            format_version=1,
            sensor_width=c.sensor_size[0],
            sensor_height=c.sensor_size[1],
            frame_width=c.frame_size[0],
            frame_height=c.frame_size[1],
            window_us_numerator=c.window_us.numerator,
            window_us_denominator=c.window_us.denominator,
            n_frames=len(db),
        )
        rows = max(1, min(len(db), (1 << 20) // (4 * c.n_words)))
        f.create_dataset("packed", data=db.packed, chunks=(rows, c.n_words))
        f.create_dataset("popcounts", data=db.popcounts)
        f.create_dataset("times_us", data=db.times_us)


def _p50(fn, runs: int) -> float:
    fn()  # warm-up: page cache, imports
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _read_packed(path: Path) -> None:
    with h5py.File(path, "r") as f:
        f["packed"][...]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--n-refs", type=int, default=500_000, help="references (default 500,000)")
    p.add_argument("--runs", type=int, default=7, help="loads per row (default 7)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.n_refs < 1 or args.runs < 1:
        p.error(f"--n-refs and --runs must be >= 1, got {args.n_refs}, {args.runs}")
    db = _random_db(args.n_refs, args.seed)
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(
        dir=args.out.parent if args.out.parent.is_dir() else None
    ) as d:
        checked, plain = Path(d) / "checked.h5", Path(d) / "plain.h5"
        db.save(checked)
        save_without_checksums(db, plain)
        for path in (checked, plain):  # both load to the same database
            np.testing.assert_array_equal(fj.ReferenceDatabase.load(path).packed, db.packed)
        rows = [
            {
                "step": "load, checksummed (as saved)",
                "s": _p50(lambda: fj.ReferenceDatabase.load(checked), args.runs),
            },
            {
                "step": "load, no checksums (old file)",
                "s": _p50(lambda: fj.ReferenceDatabase.load(plain), args.runs),
            },
            {
                "step": "read packed, Fletcher-32",
                "s": _p50(lambda: _read_packed(checked), args.runs),
            },
            {"step": "read packed, plain", "s": _p50(lambda: _read_packed(plain), args.runs)},
        ]
        sizes = {"checked_bytes": checked.stat().st_size, "plain_bytes": plain.stat().st_size}
    base = {
        r["step"].split(",")[0]: r["s"] for r in rows if "plain" in r["step"] or "old" in r["step"]
    }
    for r in rows:
        r["ms"] = round(r["s"] * 1000, 2)
        r["vs_plain"] = round(r["s"] / base[r["step"].split(",")[0]], 3)
    report = {
        "n_refs": args.n_refs,
        "frame": "86x65 (175 words)",
        "packed_bytes": int(db.packed.nbytes),
        "runs": args.runs,
        "rows": rows,
        **sizes,
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, {platform.python_version()}",
        "load_average": {"start": list(load_start), "end": list(os.getloadavg())},
    }
    md = [
        f"# Load-time cost of the integrity checks ({args.n_refs:,} references, "
        f"{db.packed.nbytes / 1e6:.0f} MB packed)",
        "",
        "| step | p50 ms | vs the same step without checksums |",
        "|---|---|---|",
        *[f"| {r['step']} | {r['ms']} | {r['vs_plain']}x |" for r in rows],
        "",
        f"File sizes: {sizes['checked_bytes']:,} B checksummed, {sizes['plain_bytes']:,} B plain.",
        f"Machine: {report['machine']}; load average (1/5/15 min) "
        f"{'/'.join(f'{v:.1f}' for v in load_start)} at start, "
        f"{'/'.join(f'{v:.1f}' for v in report['load_average']['end'])} at end "
        "(a shared machine: other work distorts timings).",
        "",
    ]
    for line in md:
        print(line)
    args.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out / "integrity_cost.json") as tmp:
        tmp.write_text(json.dumps(report, indent=1) + "\n")
    with atomic_path(args.out / "integrity_cost.md") as tmp:
        tmp.write_text("\n".join(md))
    print(f"wrote {args.out}/integrity_cost.json, integrity_cost.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
