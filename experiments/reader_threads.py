"""The measurements behind the readers' threaded passes (flash_jax.parallel), same process.

On ``--events`` random DAVIS346 events (default 2 M), best of ``--repeats``:

* packing columns into EVENT_DTYPE records, one thread against the threaded
  pass of :func:`flash_jax.make_events`, at several events per numpy call;
* the maximum of one strided record field read as uint16 (``records["x"]``)
  and as the unaligned uint32 word that ends with it, alone and split over
  two threads (both run concurrently);
* the record checks of :func:`flash_jax.validate_events` (order, x, y,
  polarity) against the same checks as plain serial field reductions;
* faery's EVT3 decode and a numpy loop, alone and side by side in two
  threads (faery holds the GIL while it decodes); skipped without faery.

Usage::

    python experiments/reader_threads.py [--events 2000000] [--repeats 9] [--out DIR]
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import _common as common  # experiments/ is on sys.path when run as a script
import numpy as np
from reader_speed import pack_into as pack  # the plain blocked packing, one definition

import flash_jax as fj
from flash_jax.events import EVENT_DTYPE
from flash_jax.parallel import split_ranges


def best_ms(fn, repeats: int) -> float:
    out = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return round(out * 1e3, 3)


def packing_rows(cols, n, repeats, pool):
    rows = []
    for block in (1 << 13, 1 << 14, 1 << 15, 1 << 16):
        ranges = split_ranges(n, block=block, min_range=2 * block, workers=2)

        def one(block=block):
            pack(np.empty(n, EVENT_DTYPE), cols, 0, n, block)

        def two(block=block, ranges=ranges):
            ev = np.empty(n, EVENT_DTYPE)
            futures = [pool.submit(pack, ev, cols, lo, hi, block) for lo, hi in ranges[1:]]
            pack(ev, cols, *ranges[0], block)
            for f in futures:
                f.result()

        rows.append(
            {
                "step": f"pack columns, {block:,} events per call",
                "one_thread_ms": best_ms(one, repeats),
                "two_threads_ms": best_ms(two, repeats),
            }
        )
    return rows


def split_in_two(fn, a, pool):
    h = len(a) // 2
    f = pool.submit(fn, a[:h])
    fn(a[h:])
    f.result()


def reduction_rows(ev, repeats, pool):
    word = np.dtype({"names": ["w"], "formats": ["<u4"], "offsets": [6], "itemsize": 13})
    rows = []
    for name, arr in (("x as uint16 field", ev["x"]), ("x as uint32 word", ev.view(word)["w"])):
        rows.append(
            {
                "step": f"max of strided {name}",
                "one_thread_ms": best_ms(lambda a=arr: a.max(), repeats),
                "two_threads_ms": best_ms(lambda a=arr: split_in_two(np.max, a, pool), repeats),
            }
        )

    def plain_checks():
        t = ev["t"]
        return (
            bool(np.less(t[1:], t[:-1]).any()),
            int(ev["x"].max()),
            int(ev["y"].max()),
            int(ev["p"].view(np.uint8).max()),
        )

    rows.append(
        {
            "step": "record checks: plain serial field reductions",
            "one_thread_ms": best_ms(plain_checks, repeats),
            "two_threads_ms": None,
        }
    )
    rows.append(
        {
            "step": "record checks: validate_events (threaded on this machine)",
            "one_thread_ms": None,
            "two_threads_ms": best_ms(lambda: fj.validate_events(ev), repeats),
        }
    )
    return rows


def faery_rows(ev, repeats, pool):
    try:
        import faery
    except ImportError:
        return []
    src = np.zeros(len(ev), faery.EVENTS_DTYPE)
    src["t"], src["x"], src["y"], src["on"] = ev["t"] - ev["t"][0], ev["x"], ev["y"], ev["p"] == 1
    with tempfile.TemporaryDirectory() as name:
        path = Path(name) / "a.raw"
        with faery.evt.Encoder(str(path), "evt3", False, fj.DAVIS346, True) as enc:
            enc.write({"events": src})

        def decode():
            with faery.evt.Decoder(str(path), None, None) as dec:
                for _ in dec:
                    pass

        def spin():
            for _ in range(10):
                ev["x"].max()

        def both():
            f = pool.submit(spin)
            decode()
            f.result()

        alone = best_ms(decode, repeats) + best_ms(spin, repeats)
        return [
            {
                "step": "faery EVT3 decode + a numpy loop (alone: the sum)",
                "one_thread_ms": round(alone, 3),
                "two_threads_ms": best_ms(both, repeats),
            }
        ]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--events", type=int, default=2_000_000)
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--out", default=None, help="output folder (default results/reader_threads/)")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else common.RESULTS / "reader_threads"
    n = args.events
    rng = np.random.default_rng(0)
    cols = (
        np.sort(rng.integers(0, 10**9, n)),
        rng.integers(0, 346, n).astype(np.uint16),
        rng.integers(0, 260, n).astype(np.uint16),
        rng.integers(0, 2, n).astype(np.int8),
    )
    ev = fj.make_events(*cols)
    load = os.getloadavg()
    with ThreadPoolExecutor(1) as pool:
        rows = packing_rows(cols, n, args.repeats, pool)
        rows.append(
            {
                "step": "make_events (validation + threaded packing)",
                "one_thread_ms": None,
                "two_threads_ms": best_ms(functools.partial(fj.make_events, *cols), args.repeats),
            }
        )
        rows += reduction_rows(ev, args.repeats, pool)
        rows += faery_rows(ev, args.repeats, pool)
    common.print_table(rows, ["step", "one_thread_ms", "two_threads_ms"])
    lines = [
        "# The readers' threaded passes: one thread against two",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, numpy {np.__version__}; "
        f"{n:,} events, best of {args.repeats}; load average at the start {load}.",
        "",
        "| step | one thread ms | two threads ms |",
        "|---|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['step']} | {common.fmt(r['one_thread_ms'] or '-')} | "
            f"{common.fmt(r['two_threads_ms'] or '-')} |"
        )
    record = {"meta": vars(args) | {"load_start": load}, "rows": rows}
    paths = common.write_results(out, "reader_threads", record, "\n".join(lines) + "\n")
    print(f"wrote {paths[0].name}, {paths[1].name} to {out}/")


if __name__ == "__main__":
    main()
