"""Online localisation: windows/s, real-time factor and latency of the Localizer (not a test).

Issue 13: the synthetic query traverse (indoor preset, QCR-like rates) is
replayed as fast as possible (``speed=None``, packets of ``--packet``)
through :class:`flash_jax.Localizer` against (a) its own reference database
and (b) a QCR-scale database of ``--n-refs`` references (1.3x10^6 by default:
the synthetic references tiled, so every window's best match is the same
reference of the first tile, ties going to the lowest index), at 0.125 ms and
1 ms windows. Per run: windows/s and the real-time factor (stream time /
time inside ``push``; each path first replays the same stream once, to
compile every shape it meets), latency p50/p90/p99/max of the searched windows (exact,
from the estimates), the batch sizes, and two bandwidth bounds: the per-query
bound (every window reads its active pixels' bit-rows, ``N/8`` bytes each)
and the batched bound (every batch reads each **distinct** bit-row once),
divided by the measured streaming-read bandwidth.

Search paths (``--search``), all in the same process on the same stream,
checked to give identical matches before anything is reported:

* ``per-query``: every window searched on its own call as soon as it closes
  (``max_batch=1``, ``layout="transposed"``): today's latency path;
* ``batched``: every push's closed windows searched together through
  ``Localizer._search_batch`` (today :meth:`flash_jax.HybridIndex.match`,
  ``layout="auto"``); the batched transposed kernel plugs in there.

Writes ``results/online_latency/online_latency.{json,md}`` (``--out``).

``--clip EVENTS`` (issue 24, the small-map target) instead indexes a
recording at ``--clip-window`` and localises the same recording against it
as ``flash-vpr localize --speed max`` does, with each search path built
cold (``warm=False``: the first pushes compile) and warm (the default
build-time warm-up), interleaved ``--repeats`` times in one process:
windows/s, p50/p99, the first estimate's latency against the median, and
the warm-up's time. Paths: ``batched`` (the default: one compiled call per
push) and ``per-query-programs`` (the same transposed index with
``query_batch=1``, one call per window: the earlier default). Writes
``clip.{json,md}``.

    python experiments/online_latency.py                  # ~3 minutes on 2 cores
    python experiments/online_latency.py --n-refs 0       # own database only
    python experiments/online_latency.py --windows 0.125ms --stream-s 1 --packet 8ms
    python experiments/online_latency.py --clip /work/shared/data/davis346_road.aedat4
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

import flash_jax as fj
from flash_jax.atomic import atomic_path
from flash_jax.bench.machine import environment, measure_bandwidth

RESULTS = Path(__file__).resolve().parent / "results" / "online_latency"
SEARCH_PATHS = {
    "per-query": dict(max_batch=1, layout="transposed"),
    "batched": dict(layout="auto"),
}


def tiled_database(db: fj.ReferenceDatabase, n_refs: int) -> fj.ReferenceDatabase:
    """``db`` repeated until it holds ``n_refs`` references (positions and times repeated)."""
    reps = -(-n_refs // len(db))

    def tile(a):
        return None if a is None else np.concatenate([a] * reps)[:n_refs]

    return fj.ReferenceDatabase(
        packed=tile(db.packed),
        popcounts=tile(db.popcounts),
        times_us=tile(db.times_us),
        config=db.config,
        positions=tile(db.positions),
        position_kind=db.position_kind,
        metadata={**db.metadata, "tiled_from": len(db)},
    )


def replay_run(db, events, window, options, *, packet):
    """Push ``events`` through a fresh Localizer; estimates (with frames), pushes, stats."""
    # warm=False: run() compiles every shape by replaying the stream first
    loc = fj.Localizer(db, window, keep_frames=True, max_empty_run=None, warm=False, **options)
    per_push = []
    for p in fj.replay(events, packet_us=packet, speed=None):
        per_push.append(loc.push(p))
    per_push.append(loc.flush())
    return per_push, loc.stats(), loc.max_batch


def distinct_rows(frames: np.ndarray) -> int:
    """Active pixels of the union of packed ``frames`` (the bit-rows a batch reads)."""
    return int(np.bitwise_count(np.bitwise_or.reduce(frames, axis=0)).sum())


def bounds(per_push, max_batch: int, row_bytes: int, bandwidth: float, n_windows: int) -> dict:
    """Bandwidth bounds, as windows/s: per query, for the run's batches, for batches of 8 / 64.

    ``rows_*`` count the bit-rows read; a batch reads each distinct row once.
    """
    frames = [np.stack(b) for b in ([e.frame for e in p if not e.empty] for p in per_push) if b]
    rows = dict(per_query=sum(int(np.bitwise_count(f).sum()) for f in frames), run=0)
    n_batches = 0
    for f in frames:  # the batches of this run: each push, in chunks of max_batch
        for b0 in range(0, len(f), max_batch):
            rows["run"] += distinct_rows(f[b0 : b0 + max_batch])
            n_batches += 1
    stream = np.concatenate(frames) if frames else np.zeros((0, 1), np.uint32)
    for b in (8, 64):  # consecutive non-empty windows of the stream, b at a time
        rows[f"batch_{b}"] = sum(distinct_rows(stream[i : i + b]) for i in range(0, len(stream), b))
    out = {
        "rows_per_window": rows["per_query"] / max(len(stream), 1),
        "distinct_rows_per_batch": rows["run"] / max(n_batches, 1),
        "distinct_rows_per_8": rows["batch_8"] / max(-(-len(stream) // 8), 1),
        "distinct_rows_per_64": rows["batch_64"] / max(-(-len(stream) // 64), 1),
    }
    for key, n_rows in rows.items():
        t = n_rows * row_bytes / bandwidth
        out[f"bound_{key}_windows_per_s"] = n_windows / t if t else math.inf
    return out


def run(db, label, window, events, warm_events, args, bandwidth):
    rows, answers = [], {}
    row_bytes = -(-len(db) // 32) * 4
    for search in args.search:
        options = dict(SEARCH_PATHS[search])
        # compile every shape the run meets: the run itself once, then a short other stretch
        replay_run(db, events, window, options, packet=args.packet)
        replay_run(db, warm_events, window, options, packet=args.packet)
        per_push, stats, max_batch = replay_run(db, events, window, options, packet=args.packet)
        ests = [e for push in per_push for e in push]
        answers[search] = [(e.window, e.index, e.score) for e in ests]
        lat = np.array([e.latency_s for e in ests if not e.empty])
        row = dict(
            database=label,
            n_refs=len(db),
            window_ms=float(fj.as_window_us(window)) / 1000,
            search=search,
            packet_ms=float(fj.as_window_us(args.packet)) / 1000,
            windows=stats.windows,
            searched=stats.searched,
            mean_active_pixels=float(np.mean([e.active_pixels for e in ests if not e.empty])),
            stream_s=stats.stream_s,
            busy_s=stats.busy_s,
            windows_per_s=stats.windows_per_s,
            real_time_factor=stats.real_time_factor,
            latency_p50_ms=float(np.percentile(lat, 50)) * 1e3,
            latency_p90_ms=float(np.percentile(lat, 90)) * 1e3,
            latency_p99_ms=float(np.percentile(lat, 99)) * 1e3,
            latency_max_ms=float(lat.max()) * 1e3,
            batches=stats.batches,
            mean_batch=stats.mean_batch,
            **bounds(per_push, max_batch, row_bytes, bandwidth, stats.windows),
        )
        rows.append(row)
        print(
            f"{label:>10} N={len(db):>9,} {row['window_ms']:g} ms {search:>9}: "
            f"{row['windows_per_s']:8,.0f} windows/s  real-time x{row['real_time_factor']:.3g}  "
            f"p50 {row['latency_p50_ms']:.3g} ms  p99 {row['latency_p99_ms']:.3g} ms  "
            f"batch {row['mean_batch']:.3g}",
            flush=True,
        )
    first = next(iter(answers.values()))
    for search, got in answers.items():
        assert got == first, f"{search} disagrees with {args.search[0]} ({label}, {window})"
    base = rows[0]["windows_per_s"]
    for row in rows:
        row["windows_per_s_vs_" + args.search[0]] = row["windows_per_s"] / base
    return rows, first


def markdown(meta, rows) -> str:
    lines = [
        "# Online localisation: the Localizer on a replayed stream",
        "",
        f"Machine: {meta['machine']}, {meta['cpus']} CPUs, jax {meta['jax']}; load "
        f"{meta['load_start']} at start, {meta['load_end']} at end (shared machine). "
        f"Streaming read {meta['bandwidth_GB_per_s']:.1f} GB/s. Query: {meta['query']}, "
        f"{meta['stream_s']} s of stream from {meta['start_s']} s, replayed at speed=max in "
        f"packets of {meta['packet']}. Ratios are against `{meta['baseline']}` in the same "
        "process; all paths gave identical matches.",
        "",
        "| database | N | window | search | windows/s | real-time factor | p50 | p99 | max | "
        "mean batch | vs baseline | bound: per query | this run's batches | batches of 64 |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    key = "windows_per_s_vs_" + meta["baseline"]
    for r in rows:
        lines.append(
            f"| {r['database']} | {r['n_refs']:,} | {r['window_ms']:g} ms | {r['search']} | "
            f"{r['windows_per_s']:,.0f} | {r['real_time_factor']:.3g} | "
            f"{r['latency_p50_ms']:.3g} ms | {r['latency_p99_ms']:.3g} ms | "
            f"{r['latency_max_ms']:.3g} ms | {r['mean_batch']:.3g} | {r[key]:.2f}x | "
            f"{r['bound_per_query_windows_per_s']:,.0f} | {r['bound_run_windows_per_s']:,.0f} | "
            f"{r['bound_batch_64_windows_per_s']:,.0f} |"
        )
    lines += [
        "",
        "Bit-rows read (each N/8 bytes): per window, and distinct per batch of consecutive "
        "non-empty windows:",
        "",
        "| database | window | active px | rows / window | distinct / 8 windows | "
        "distinct / 64 windows |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if r["search"] != meta["baseline"]:
            continue
        lines.append(
            f"| {r['database']} | {r['window_ms']:g} ms | {r['mean_active_pixels']:.3g} | "
            f"{r['rows_per_window']:.3g} | {r['distinct_rows_per_8']:.3g} | "
            f"{r['distinct_rows_per_64']:.3g} |"
        )
    lines += [
        "",
        "Real-time factor = stream time / wall time inside `push`/`flush` (>= 1 keeps up; "
        "8,000 windows/s at 0.125 ms). Latency = wall time from the start of the `push` that "
        "closed a window to its estimate. Bounds = windows / (bit-rows read x N/8 bytes / "
        "streaming bandwidth): per query, every window reads its active rows; for batches, each "
        "distinct row once per batch (what a batched transposed kernel could reach).",
        "",
    ]
    return "\n".join(lines)


def clip_run(path, args) -> list[dict]:
    """The small-map target: a recording localised against its own database (module docstring)."""
    from flash_jax.online import event_chunks, paced_packets
    from flash_jax.readers import load_events

    ef = load_events(path)
    db = fj.ReferenceDatabase.from_events(ef.events, args.clip_window, sensor_size=ef.sensor_size)
    transposed = db.index(layout="transposed")
    # one compiled call per window, the earlier default: the same arrays, query_batch=1
    per_query = dataclasses.replace(transposed, query_batch=1)
    sources = {"batched": transposed, "per-query-programs": per_query}
    chunks, _ = event_chunks(path, sensor_size=db.config.sensor_size)
    packets = list(paced_packets(chunks, packet_us=fj.as_window_us(args.packet), speed=None))
    rows, answers = [], {}
    for rep in range(args.repeats):
        for warm in (False, True):
            for label, index in sources.items():
                t = time.perf_counter()
                loc = fj.Localizer(index, frame_config=db.config, warm=warm)
                build_s = time.perf_counter() - t
                ests = [e for pk in packets for e in loc.push(pk)] + loc.flush()
                s = loc.stats()
                lat = [e.latency_s for e in ests if not e.empty]
                answers[label] = [(e.window, e.index) for e in ests]
                rows.append(
                    dict(
                        repeat=rep,
                        path=label,
                        warm=warm,
                        windows=s.windows,
                        n_refs=len(db),
                        windows_per_s=s.windows_per_s,
                        real_time_factor=s.real_time_factor,
                        p50_ms=s.latency_p50_s * 1e3,
                        p99_ms=s.latency_p99_s * 1e3,
                        first_ms=lat[0] * 1e3,
                        first_vs_p50=lat[0] / float(np.median(lat)),
                        build_and_warm_up_s=build_s,
                        mean_batch=s.mean_batch,
                    )  # fmt: skip
                )
    assert answers["batched"] == answers["per-query-programs"]
    return rows


def clip_markdown(meta, rows) -> str:
    lines = [
        "# Online localisation on a recording against its own database (small map)",
        "",
        f"Machine: {meta['machine']}, {meta['cpus']} CPUs, jax {meta['jax']}; load "
        f"{meta['load_start']} at start, {meta['load_end']} at end (shared machine: compare "
        f"within the run). Recording `{meta['clip']}`, indexed at {meta['window']} "
        f"({meta['n_refs']:,} references), replayed at speed=max in packets of "
        f"{meta['packet']}; both paths gave identical matches. Repeats interleaved.",
        "",
        "| repeat | path | warm-up | windows/s | real-time factor | p50 | p99 | first estimate | "
        "first / median | build + warm-up | mean batch |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['repeat']} | {r['path']} | {'yes' if r['warm'] else 'no'} | "
            f"{r['windows_per_s']:,.0f} | {r['real_time_factor']:.3g} | {r['p50_ms']:.3g} ms | "
            f"{r['p99_ms']:.3g} ms | {r['first_ms']:.3g} ms | {r['first_vs_p50']:.2f} | "
            f"{r['build_and_warm_up_s']:.2f} s | {r['mean_batch']:.3g} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clip", default=None, help="a recording: the small-map run instead")
    p.add_argument("--clip-window", default="0.125ms", help="window of the --clip database")
    p.add_argument("--repeats", type=int, default=2, help="--clip: interleaved repeats")
    p.add_argument("--windows", default="0.125ms,1ms", help="comma-separated windows")
    p.add_argument("--n-refs", type=int, default=1_300_000, help="QCR-scale size (0: skip)")
    p.add_argument("--stream-s", type=float, default=0.25, help="seconds of query stream")
    p.add_argument("--start-s", type=float, default=1.0, help="offset into the query traverse")
    p.add_argument("--warm-s", type=float, default=0.05, help="other stream replayed first")
    p.add_argument("--packet", default="1ms", help="packet duration (replay packet_us)")
    p.add_argument(
        "--search",
        default="per-query,batched",
        help=f"comma-separated search paths, the first is the baseline: {list(SEARCH_PATHS)}",
    )
    p.add_argument("--duration", type=float, default=None, help="synthetic traverse seconds")
    p.add_argument("--cache", default=str(Path.home() / ".cache" / "flash_jax"))
    p.add_argument("--bandwidth-bytes", type=int, default=1 << 29)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.clip is not None:
        load_start = os.getloadavg()
        rows = clip_run(args.clip, args)
        meta = dict(
            machine=environment()["processor"] or platform.machine(), cpus=os.cpu_count(),
            jax=jax.__version__, load_start=[round(v, 2) for v in load_start],
            load_end=[round(v, 2) for v in os.getloadavg()], clip=Path(args.clip).name,
            window=args.clip_window, n_refs=rows[0]["n_refs"], packet=args.packet,
        )  # fmt: skip
        args.out.mkdir(parents=True, exist_ok=True)
        with atomic_path(args.out / "clip.json") as tmp:
            tmp.write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
        text = clip_markdown(meta, rows)
        with atomic_path(args.out / "clip.md") as tmp:
            tmp.write_text(text)
        print(text)
        return rows
    args.search = [s.strip() for s in args.search.split(",") if s.strip()]
    unknown = [s for s in args.search if s not in SEARCH_PATHS]
    if unknown or not args.search:
        p.error(f"unknown --search {unknown}; choose from {list(SEARCH_PATHS)}")
    windows = [w.strip() for w in args.windows.split(",") if w.strip()]
    load_start = os.getloadavg()
    from flash_jax.simulator import synthetic_pair

    ref, qry = synthetic_pair(preset="indoor", duration_s=args.duration, cache_dir=args.cache)
    t0 = int(qry.events["t"][0] + args.start_s * 1e6)
    t1 = int(t0 + args.stream_s * 1e6)
    events = fj.events_between(qry.events, t0, t1)
    warm = fj.events_between(qry.events, int(t0 - args.warm_s * 1e6), t0)
    if not len(events) or not len(warm):
        p.error(f"the query traverse has no events in {args.start_s} s + {args.stream_s} s")
    bandwidth = measure_bandwidth(args.bandwidth_bytes)["streaming_B_per_s"]
    rows, builds = [], {}
    for window in windows:
        own = fj.ReferenceDatabase.from_traverse(ref, window)
        own_rows, own_answer = run(own, "own", window, events, warm, args, bandwidth)
        rows += own_rows
        if args.n_refs:
            big = tiled_database(own, args.n_refs)
            t = time.perf_counter()
            big.index(layout="dense"), big.index(layout="transposed")
            builds[window] = time.perf_counter() - t
            big_rows, big_answer = run(big, "qcr-scale", window, events, warm, args, bandwidth)
            # the tiles are copies: the best match is the own database's, in the first tile
            assert big_answer == own_answer, "the tiled database changed a match"
            rows += big_rows
            del big
    meta = dict(
        machine=environment()["processor"] or platform.machine(),
        cpus=os.cpu_count(),
        jax=jax.__version__,
        load_start=[round(v, 2) for v in load_start],
        load_end=[round(v, 2) for v in os.getloadavg()],
        bandwidth_GB_per_s=bandwidth / 1e9,
        query=f"synthetic {qry.name}",
        reference=f"synthetic {ref.name}",
        stream_s=args.stream_s,
        start_s=args.start_s,
        packet=args.packet,
        baseline=args.search[0],
        search_paths={k: SEARCH_PATHS[k] for k in args.search},
        index_build_s=builds,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out / "online_latency.json") as tmp:
        tmp.write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    text = markdown(meta, rows)
    with atomic_path(args.out / "online_latency.md") as tmp:
        tmp.write_text(text)
    print(text)
    print(f"wrote {args.out}/online_latency.json, .md")
    return rows


if __name__ == "__main__":
    main()
