"""Reader speed: load_events against each format's independent decoder alone, same process.

For every format a synthetic stream of ``--events`` events (346x260, or
640x480 for DSEC and Prophesee) is written with that format's own writer
(h5py, hdf5plugin's Blosc, numpy, pyarrow, faery), then read ``--repeats``
times by (a) the independent decoder alone, producing its own arrays
(h5py datasets, ``pyarrow.parquet.read_table`` + ``to_numpy``, faery's
decoder, ``pyarrow.csv`` with ``t`` as strings, ``np.load``), and (b)
:func:`flash_jax.load_events`, which also validates, converts to
``EVENT_DTYPE`` and checks order. The best time of each is kept; the table
gives events/s, the file size and ``ratio = load_events time / decoder
time`` (the issue's target: <= 1.5 for binary formats; text >= 5 M ev/s).
Every load is checked to return the written events exactly.

Peak memory of ``load_events`` is measured with :mod:`tracemalloc` (numpy
buffers are traced; memory allocated inside Rust/C++ decoders is not) and
given relative to the result's size.

Usage::

    python experiments/reader_speed.py [--events 2000000] [--repeats 3] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

import flash_jax as fj
from flash_jax.atomic import atomic_path

RESULTS = Path(__file__).resolve().parent.parent / "results"


def synthetic(n, size, seed=0, t0=1_600_000_000_000_000):
    rng = np.random.default_rng(seed)
    # Camera-like density (<= 50 µs apart, up to 20 s), as before the reader's own EVT3 time
    # base (faery 0.7.1 alone misdecodes gaps of ~0.1 s or more across the 24-bit wrap).
    span = max(1000, min(20_000_000, 50 * n))
    t = t0 + np.sort(rng.integers(0, span, n))
    return fj.make_events(
        t,
        rng.integers(0, size[0], n),
        rng.integers(0, size[1], n),
        rng.integers(0, 2, n),
        sensor_size=size,
    )


def best(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def cpu_time(fn):
    """Process CPU time (user + system, all threads) of one call: less disturbed than wall
    time by other processes on a loaded machine; pyarrow's threads add up here."""
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def peak_bytes(fn):
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def pack_whole(cols, t_offset=0):
    t, x, y, p = (np.asarray(c) for c in cols)
    out = np.empty(len(t), fj.EVENT_DTYPE)
    out["t"] = t
    if t_offset:
        out["t"] += t_offset
    out["x"], out["y"], out["p"] = x, y, p
    return out


def pack_into(out, cols, lo, hi, block, t_offset=0):
    """Plain numpy: events ``lo:hi`` of the four columns into the records ``out``,
    ``block`` events per field write (also used by ``reader_threads.py``)."""
    t, x, y, p = cols
    for s in range(lo, hi, block):
        e = min(hi, s + block)
        o = out[s:e]
        o["t"] = t[s:e]
        if t_offset:
            o["t"] += t_offset
        o["x"], o["y"], o["p"] = x[s:e], y[s:e], p[s:e]


def pack_blocked(cols, t_offset=0):
    cols = tuple(np.asarray(c) for c in cols)
    out = np.empty(len(cols[0]), fj.EVENT_DTYPE)
    pack_into(out, cols, 0, len(out), 1 << 14, t_offset)
    return out


def join_packets(packets):
    """The bare container step of a packet decoder: its 13-byte records joined into one
    EVENT_DTYPE array by byte copies, no checks."""
    packets = [q for q in packets if len(q)]
    out = np.empty(sum(len(q) for q in packets), fj.EVENT_DTYPE)
    if packets:
        np.concatenate([q.view(np.uint8) for q in packets], out=out.view(np.uint8))
    return out


def check_records(rec):
    """The bare O(n) checks of records already in the container layout: order of t, max
    of x and y, the polarity bytes (plain numpy reductions)."""
    t = rec["t"]
    return (t[1:] < t[:-1]).any(), rec["x"].max(), rec["y"].max(), rec["p"].view(np.uint8).max()


def floor_steps(kind, t_offset=0):
    """The container step(s) timed for the floor (the fastest of them is kept)."""
    if kind == "columns":
        return [lambda out: pack_whole(out, t_offset), lambda out: pack_blocked(out, t_offset)]
    if kind == "packets":
        return [join_packets]
    if kind == "records":
        return [check_records]
    return []


def cases(tmp: Path, n: int, only=()):
    """(name, path, load kwargs, expected events, independent decoder, decoder name,
    floor kind, t_offset): the floor kind says which bare container step follows the
    decoder (see floor_steps). ``only``: substrings of the format names to keep (all
    when empty); the files of the others are not written."""
    import h5py

    def want(*names):
        return not only or any(o in name for o in only for name in names)

    out = []
    ev = synthetic(n, (346, 260))
    path = fj.save_events(tmp / "flash.h5", ev, sensor_size=(346, 260))

    def h5_alone(p=path):
        with h5py.File(p, "r") as f:
            return [f[f"events/{c}"][()] for c in "txyp"]

    out.append(("flash hdf5", path, {}, ev, h5_alone, "h5py", "columns", 0))

    dsec = synthetic(n, (640, 480))
    offset = int(dsec["t"][0])
    for label, comp in (("dsec", None), ("dsec blosc", "blosc")):
        if not want(label):
            continue
        p = tmp / f"{label.replace(' ', '_')}.h5"
        kw = {}
        if comp:
            try:
                import hdf5plugin
            except ImportError:
                continue
            kw = dict(chunks=(min(1 << 16, n),), **hdf5plugin.Blosc())
        with h5py.File(p, "w") as f:
            g = f.create_group("events")
            g.create_dataset("t", data=(dsec["t"] - offset).astype(np.uint32), **kw)
            for c in "xy":
                g.create_dataset(c, data=dsec[c], **kw)
            g.create_dataset("p", data=dsec["p"].astype(np.uint8), **kw)
            f["t_offset"] = np.int64(offset)

        def dsec_alone(p=p):
            with h5py.File(p, "r") as f:
                return [f[f"events/{c}"][()] for c in "txyp"]

        out.append(
            (label, p, {"sensor_size": (640, 480)}, dsec, dsec_alone, "h5py", "columns", offset)
        )

    np.save(tmp / "ev.npy", ev)
    out.append(
        (
            "npy",
            tmp / "ev.npy",
            {"sensor_size": (346, 260)},
            ev,
            lambda: np.load(tmp / "ev.npy"),
            "np.load",
            "records",
            0,
        )
    )

    try:
        import pyarrow as pa
        import pyarrow.csv as pcsv
        import pyarrow.parquet as pq
    except ImportError:
        pa = None
    if pa is not None and want("parquet", "text (UZH seconds)"):
        pq.write_table(
            pa.table({c: ev[c] for c in "txyp"}), tmp / "ev.parquet", row_group_size=1 << 20
        )

        def pq_alone():
            table = pq.read_table(tmp / "ev.parquet")
            return [table.column(c).to_numpy() for c in "txyp"]

        out.append(
            (
                "parquet",
                tmp / "ev.parquet",
                {"sensor_size": (346, 260)},
                ev,
                pq_alone,
                "pyarrow",
                "columns",
                0,
            )
        )
        txt = tmp / "ev.txt"
        with open(txt, "w") as fh:
            step = 1 << 18
            for i in range(0, n, step):
                part = ev[i : i + step]
                sec, us = np.divmod(part["t"], 10**6)
                cols = np.stack([sec, us, part["x"], part["y"], part["p"]], axis=1)
                np.savetxt(fh, cols, fmt="%d.%06d %d %d %d")

        def csv_alone():
            table = pcsv.read_csv(
                txt,
                read_options=pcsv.ReadOptions(column_names=list("txyp")),
                parse_options=pcsv.ParseOptions(delimiter=" "),
                convert_options=pcsv.ConvertOptions(
                    column_types={
                        "t": pa.binary(),
                        "x": pa.int64(),
                        "y": pa.int64(),
                        "p": pa.int64(),
                    }
                ),
            )
            return [table.column(c) for c in "txyp"]

        out.append(
            (
                "text (UZH seconds)",
                txt,
                {"sensor_size": (346, 260)},
                ev,
                csv_alone,
                "pyarrow.csv, t as bytes",
                None,  # the target is absolute (>= 5 M ev/s): t still has to be parsed
                0,
            )
        )

    try:
        import faery
    except ImportError:
        faery = None
    try:
        import aedat
    except ImportError:
        aedat = None
    if faery is not None and aedat is not None and want("aedat4 (faery-written)"):
        rec = np.zeros(n, faery.EVENTS_DTYPE)
        rec["t"], rec["x"], rec["y"], rec["on"] = ev["t"], ev["x"], ev["y"], ev["p"] == 1
        faery.events_stream_from_array(rec, dimensions=(346, 260)).to_file(tmp / "ev.aedat4")

        def aedat_alone():
            return [q["events"] for q in aedat.Decoder(str(tmp / "ev.aedat4")) if "events" in q]

        out.append(
            (
                "aedat4 (faery-written)",
                tmp / "ev.aedat4",
                {},
                ev,
                aedat_alone,
                "aedat",
                "packets",
                0,
            )
        )
    if faery is not None and want("prophesee evt2", "prophesee evt3", "prophesee dat", "es"):
        pev = synthetic(n, (640, 480), t0=0)
        src = np.zeros(n, faery.EVENTS_DTYPE)
        src["t"], src["x"], src["y"], src["on"] = pev["t"], pev["x"], pev["y"], pev["p"] == 1
        for version in ("evt2", "evt3"):
            p = tmp / f"{version}.raw"
            with faery.evt.Encoder(str(p), version, False, (640, 480), True) as enc:
                for i in range(0, n, 1 << 20):
                    enc.write({"events": src[i : i + (1 << 20)]})

            def evt_alone(p=p):
                with faery.evt.Decoder(str(p), None, None) as dec:
                    return [q["events"] for q in dec if "events" in q]

            out.append((f"prophesee {version}", p, {}, pev, evt_alone, "faery", "packets", 0))
        dat = np.zeros(n, [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
        dat["t"], dat["x"], dat["y"], dat["payload"] = pev["t"], pev["x"], pev["y"], pev["p"]
        p = tmp / "ev.dat"
        with faery.dat.Encoder(str(p), "dat2", "cd", False, (640, 480)) as enc:
            enc.write(dat)

        def dat_alone(p=p):
            with faery.dat.Decoder(str(p), None, None) as dec:
                return list(dec)

        out.append(("prophesee dat", p, {}, pev, dat_alone, "faery", "packets", 0))
        p = tmp / "ev.es"
        flipped = src.copy()  # Event Stream counts y from the bottom row
        flipped["y"] = 479 - src["y"]
        with faery.es.Encoder(str(p), "dvs", False, (640, 480)) as enc:
            enc.write(flipped)

        def es_alone(p=p):
            with faery.es.Decoder(str(p), 0) as dec:
                return list(dec)

        out.append(("event stream es", p, {}, pev, es_alone, "faery", "packets", 0))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--events", type=int, default=2_000_000, help="events per file")
    p.add_argument("--repeats", type=int, default=3, help="timed reads per reader (best kept)")
    p.add_argument("--out", default=None, help="output folder (default results/reader_speed/)")
    p.add_argument(
        "--formats",
        default="",
        help="comma-separated substrings of the format names to run (default: all), e.g. 'evt3'",
    )
    args = p.parse_args(argv)
    only = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    if args.events < 10 or args.repeats < 1:
        p.error(f"--events must be >= 10 and --repeats >= 1, got {args.events}, {args.repeats}")
    out_dir = Path(args.out) if args.out else RESULTS / "reader_speed"
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="reader_speed_"))
    rows = []
    load_start = os.getloadavg()
    try:
        for name, path, kwargs, expected, alone, decoder, kind, t_offset in cases(
            tmp, args.events, only
        ):
            if only and not any(o in name for o in only):
                continue
            # One untimed call of each first (a library's first call in the process pays its
            # set-up: pyarrow's took ~15x its steady time), then decoder and load_events
            # alternate, so a burst of load hits both alike.
            alone()
            fj.load_events(path, **kwargs)
            t_alone = t_ours = c_alone = c_ours = float("inf")
            for _ in range(args.repeats):
                t_alone = min(t_alone, best(alone, 1)[0])
                took, got = best(lambda: fj.load_events(path, **kwargs), 1)
                t_ours = min(t_ours, took)
                c_alone = min(c_alone, cpu_time(alone))
                c_ours = min(c_ours, cpu_time(lambda: fj.load_events(path, **kwargs)))
            if not np.array_equal(got.events, expected):
                raise SystemExit(f"{name}: load_events did not return the written events")
            decoded = alone()
            t_step = min(
                (
                    best(lambda step=step, d=decoded: step(d), args.repeats)[0]
                    for step in floor_steps(kind, t_offset)
                ),
                default=None,
            )
            del decoded
            peak = peak_bytes(lambda: fj.load_events(path, **kwargs))
            n = len(expected)
            rows.append(
                {
                    "format": name,
                    "events": n,
                    "file_MB": round(os.path.getsize(path) / 1e6, 1),
                    "decoder": decoder,
                    "decoder_Mev_s": round(n / t_alone / 1e6, 2),
                    "load_events_Mev_s": round(n / t_ours / 1e6, 2),
                    "ratio": round(t_ours / t_alone, 2),
                    "cpu_ratio": round(c_ours / c_alone, 2) if c_alone > 0 else None,
                    "container_step": kind,
                    "floor_ratio": None
                    if t_step is None
                    else round((t_alone + t_step) / t_alone, 2),
                    "peak_over_result": round(peak / expected.nbytes, 2),
                }
            )
            r = rows[-1]
            print(
                f"{name:22s} {r['file_MB']:7.1f} MB  {decoder:24s} {r['decoder_Mev_s']:7.2f}  "
                f"load_events {r['load_events_Mev_s']:7.2f} M ev/s  ratio {r['ratio']:5.2f}  "
                f"cpu {r['cpu_ratio']}  "
                f"floor {r['floor_ratio'] if r['floor_ratio'] is not None else '-':>5}  "
                f"peak {r['peak_over_result']:.2f}x",
                flush=True,
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    meta = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.python_version()}",
        "load_average_at_start": load_start,
        "load_average_at_end": os.getloadavg(),
        "events": args.events,
        "repeats": args.repeats,
        "formats": list(only) or "all",
    }
    with atomic_path(out_dir / "reader_speed.json") as tmp_json:
        tmp_json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    loads = [
        tuple(round(v, 2) for v in meta[k])
        for k in ("load_average_at_start", "load_average_at_end")
    ]
    lines = [
        "# Reader speed: load_events vs the independent decoder alone",
        "",
        f"Machine: {meta['machine']}; {args.events:,} events per file, best of {args.repeats} "
        "(decoder and load_events alternating); shared machine, load average (1, 5, 15 min) "
        f"{loads[0]} at the start, {loads[1]} at the end.",
        "",
        "* ratio = load_events time / decoder time (wall, target <= 1.5 for binary formats); "
        "cpu = the same with process CPU time (user + system, all threads: pyarrow's "
        "parquet/CSV baselines use two threads, the rest one), less disturbed by other "
        "processes on a loaded machine.",
        "* floor = (decoder + the bare container step) / decoder, the step timed alone on the "
        "decoder's own output: `columns`: its four columns written into a new EVENT_DTYPE array "
        "(the faster of whole-field and 16K-block writes; DSEC: + t_offset), `packets`: its "
        "13-byte packets joined into one array by byte copies, `records`: the four plain numpy "
        "reductions a record array needs (order of t, max x, max y, polarity bytes). No "
        "error handling or options: the container step's own cost with plain numpy; what "
        "the ratio has above it is validation and bookkeeping (below it: noise, or a faster "
        "way than the plain one, e.g. the blocked order check of records).",
        "* peak = tracemalloc peak of load_events / result bytes (numpy buffers only).",
        "",
        "| format | file MB | decoder | decoder M ev/s | load_events M ev/s | ratio | cpu | "
        "container step | floor | peak |",
        "|---|---:|---|---:|---:|---:|---:|---|---:|---:|",
    ]
    for r in rows:
        floor = "-" if r["floor_ratio"] is None else r["floor_ratio"]
        step = r["container_step"] or "(t parse)"
        lines.append(
            f"| {r['format']} | {r['file_MB']} | {r['decoder']} | {r['decoder_Mev_s']} | "
            f"{r['load_events_Mev_s']} | {r['ratio']} | {r['cpu_ratio']} | {step} | {floor} | "
            f"{r['peak_over_result']}x |"
        )
    with atomic_path(out_dir / "reader_speed.md") as tmp_md:
        tmp_md.write_text("\n".join(lines) + "\n")
    print(f"wrote reader_speed.json, reader_speed.md to {out_dir}/")


if __name__ == "__main__":
    main()
