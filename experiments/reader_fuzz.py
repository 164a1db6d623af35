"""Damaged files against every reader: a clear error or a read, never a traceback or a hang.

For each format a small valid file is written with that format's own writer
(numpy, h5py, hdf5plugin's Blosc, pyarrow, faery; formats whose library is
missing are skipped and listed). Then ``--trials`` damaged copies of it are
made, in turn: 1-3 flipped bits, a truncation at a random byte, 32 random
bytes over a random place. Each copy goes through
:func:`flash_jax.load_events` with a time limit of ``--seconds``, and the
outcome is counted:

* ``read``: it loaded (damage in the payload of a format without checksums
  reads as other events: not detectable from the file alone);
* ``clear error``: ValueError / TypeError, the readers' contract;
* ``hang``: the time limit passed (SIGALRM; POSIX only);
* anything else: a traceback a user would see, listed by exception type and
  message. These are reader bugs.

Usage::

    python experiments/reader_fuzz.py [--trials 300] [--seconds 5] [--seed 0] [--out DIR]
        [--formats "raw_events hdf5,metavision hdf5"]
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import signal
import tempfile
from pathlib import Path

import _common as common  # experiments/ is on sys.path when run as a script
import numpy as np

import flash_jax as fj

SIZE = (346, 260)


class _TimeLimit(Exception):
    pass


def _alarm(signum, frame):
    raise _TimeLimit


def sources(tmp: Path, n: int, seed: int) -> tuple[dict[str, Path], list[str]]:
    """Valid files, one per format, and the formats skipped (library missing)."""
    rng = np.random.default_rng(seed)
    t = 1_600_000_000_000_000 + np.sort(rng.integers(0, 50 * n, n))
    ev = fj.make_events(
        t, rng.integers(0, SIZE[0], n), rng.integers(0, SIZE[1], n), rng.integers(0, 2, n)
    )
    files: dict[str, Path] = {}
    skipped: list[str] = []
    np.save(tmp / "a.npy", ev)
    files["npy"] = tmp / "a.npy"
    np.savez(tmp / "a.npz", **{k: ev[k] for k in "txyp"})
    files["npz"] = tmp / "a.npz"
    fj.save_events(tmp / "a.h5", ev, sensor_size=SIZE)
    files["flash hdf5"] = tmp / "a.h5"
    with open(tmp / "a.txt", "w") as fh:
        for r in ev:
            fh.write(f"{r['t'] // 10**6}.{r['t'] % 10**6:06d} {r['x']} {r['y']} {r['p']}\n")
    files["text"] = tmp / "a.txt"
    try:
        import h5py
        import hdf5plugin

        with h5py.File(tmp / "dsec.h5", "w") as f:
            for k, v in (
                ("t", (ev["t"] - t[0]).astype(np.uint32)),
                ("x", ev["x"]),
                ("y", ev["y"]),
                ("p", ev["p"].astype(np.uint8)),
            ):
                f.create_dataset(
                    f"events/{k}", data=v, chunks=(max(1, n // 5),), **hdf5plugin.Blosc()
                )
            f["t_offset"] = np.int64(t[0])
        files["dsec blosc"] = tmp / "dsec.h5"
    except ImportError:
        skipped.append("dsec blosc (hdf5plugin)")
    import h5py

    # raw_events as evlib writes it (gzip, float64 seconds, int32 x/y, bool p) and
    # Prophesee Metavision HDF5 records (gzip-compressed: the fuzz cannot use ECF here)
    with h5py.File(tmp / "raw_events.h5", "w") as f:
        for k, v in (
            ("t", ev["t"] / 1e6),
            ("x", ev["x"].astype(np.int32)),
            ("y", ev["y"].astype(np.int32)),
            ("p", ev["p"] == 1),
        ):
            f.create_dataset(f"raw_events/{k}", data=v, compression="gzip", maxshape=(None,))
    files["raw_events hdf5"] = tmp / "raw_events.h5"
    cd = np.zeros(n, {"names": list("xypt"), "formats": ["<u2", "<u2", "<i2", "<i8"]})
    for k in "txyp":
        cd[k] = ev[k]
    with h5py.File(tmp / "metavision.hdf5", "w") as f:
        f.attrs["geometry"] = f"{SIZE[0]}x{SIZE[1]}".encode()
        f.attrs["format"] = b"ECF"
        f.create_dataset("CD/events", data=cd, chunks=(max(1, n // 5),), compression="gzip")
    files["metavision hdf5"] = tmp / "metavision.hdf5"
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table({k: ev[k] for k in "txyp"}), tmp / "a.parquet")
        files["parquet"] = tmp / "a.parquet"
    except ImportError:
        skipped.append("parquet (pyarrow)")
    try:
        import faery
    except ImportError:
        skipped.append("aedat4, evt2, evt3, dat, es (faery)")
        return files, skipped
    src = np.zeros(n, faery.EVENTS_DTYPE)
    src["t"], src["x"], src["y"], src["on"] = ev["t"] - t[0], ev["x"], ev["y"], ev["p"] == 1
    faery.events_stream_from_array(src, dimensions=SIZE).to_file(tmp / "a.aedat4")
    files["aedat4"] = tmp / "a.aedat4"
    for version in ("evt2", "evt3"):
        with faery.evt.Encoder(str(tmp / f"{version}.raw"), version, False, SIZE, True) as enc:
            enc.write({"events": src})
        files[version] = tmp / f"{version}.raw"
    dat = np.zeros(n, [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
    dat["t"], dat["x"], dat["y"], dat["payload"] = src["t"], src["x"], src["y"], src["on"]
    with faery.dat.Encoder(str(tmp / "a.dat"), "dat2", "cd", False, SIZE) as enc:
        enc.write(dat)
    files["dat"] = tmp / "a.dat"
    with faery.es.Encoder(str(tmp / "a.es"), "dvs", False, SIZE) as enc:
        enc.write(src)
    files["es"] = tmp / "a.es"
    return files, skipped


def damaged(data: bytes, trial: int, rng) -> bytes:
    d = bytearray(data)
    kind = trial % 3
    if kind == 0:
        for _ in range(int(rng.integers(1, 4))):
            i = int(rng.integers(0, len(d)))
            d[i] ^= 1 << int(rng.integers(0, 8))
    elif kind == 1:
        d = d[: int(rng.integers(1, len(d)))]
    else:
        i = int(rng.integers(0, max(1, len(d) - 64)))
        d[i : i + 32] = rng.integers(0, 256, 32).astype(np.uint8).tobytes()
    return bytes(d)


def outcome(path: Path, seconds: int) -> str:
    signal.alarm(seconds)
    try:
        fj.load_events(path, sensor_size=SIZE)
        return "read"
    except _TimeLimit:
        return "hang"
    except (ValueError, TypeError):
        return "clear error"
    except BaseException as err:  # noqa: BLE001 - counting what escapes is the point
        if isinstance(err, KeyboardInterrupt):
            raise
        return f"{type(err).__name__}: {str(err)[:120]}"
    finally:
        signal.alarm(0)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=300, help="damaged copies per format")
    p.add_argument("--seconds", type=int, default=5, help="time limit per read")
    p.add_argument("--events", type=int, default=5000, help="events per valid file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output folder (default results/reader_fuzz/)")
    p.add_argument(
        "--formats", default=None, help="comma-separated format labels to run (default: all)"
    )
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else common.RESULTS / "reader_fuzz"
    signal.signal(signal.SIGALRM, _alarm)
    rng = np.random.default_rng(args.seed)
    rows = []
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        files, skipped = sources(tmp, args.events, args.seed)
        if args.formats:
            wanted = [w.strip() for w in args.formats.split(",") if w.strip()]
            unknown = [w for w in wanted if w not in files]
            if unknown:
                p.error(f"unknown --formats {unknown}; available: {sorted(files)}")
            files = {k: v for k, v in files.items() if k in wanted}
        for fmt, path in files.items():
            data = path.read_bytes()
            counts: collections.Counter = collections.Counter()
            for trial in range(args.trials):
                bad = tmp / f"damaged{path.suffix}"
                bad.write_bytes(damaged(data, trial, rng))
                counts[outcome(bad, args.seconds)] += 1
            other = {k: v for k, v in counts.items() if k not in ("read", "clear error", "hang")}
            rows.append(
                {
                    "format": fmt,
                    "trials": args.trials,
                    "read": counts["read"],
                    "clear_error": counts["clear error"],
                    "hang": counts["hang"],
                    "other": other,
                }
            )
            print(
                f"{fmt:12s} read {counts['read']:4d}  clear error {counts['clear error']:4d}  "
                f"hang {counts['hang']:3d}  other {sum(other.values()):3d} {other or ''}"
            )
    lines = [
        "# Damaged files against every reader",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, {platform.python_version()}; "
        f"{args.events} events per valid file, {args.trials} damaged copies per format (bit flips, "
        f"truncations, 32 random bytes, in turn), seed {args.seed}, {args.seconds} s per read.",
        "",
        "| format | trials | read | clear error | hang | other (a traceback) |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        other = "; ".join(f"{k} x{v}" for k, v in r["other"].items()) or "0"
        counts = f"{r['trials']} | {r['read']} | {r['clear_error']} | {r['hang']}"
        lines.append(f"| {r['format']} | {counts} | {other} |")
    if skipped:
        lines += ["", f"Skipped (library not installed): {', '.join(skipped)}."]
    record = {"meta": vars(args) | {"skipped": skipped}, "rows": rows}
    paths = common.write_results(out, "reader_fuzz", record, "\n".join(lines) + "\n")
    print(f"wrote {paths[0].name}, {paths[1].name} to {out}/")


if __name__ == "__main__":
    main()
