"""Scaling of the distributed index with the process count (issue 23).

For each database size N of ``--sizes`` (default 10^6 and 5.8x10^6, the
Brisbane scale: 86x65 frames, 175 words, ``--density`` 89 active pixels per
frame on average, :func:`flash_jax.bench.workload.generate_frames`) the script
writes one database file (cached in ``--cache`` and reused by later runs), and
for each process count P of ``--processes`` (default 1, 2) starts P local
processes (:func:`flash_jax.search.distributed.launch_local`). Each process:

1. joins the runtime (:func:`~flash_jax.search.distributed.initialize`,
   gloo collectives on CPU);
2. reads only its rows (``ReferenceDatabase.load(path, refs=process_slice(N))``,
   checksums verified) and builds its part
   (:meth:`~flash_jax.search.distributed.DistributedIndex.from_database`,
   ``--layout``, default dense);
3. for each query batch size B of ``--batches`` (default 1 and 16): one
   warm-up (compile) search, then ``--repeats`` timed
   :meth:`~flash_jax.search.distributed.DistributedIndex.search` calls
   (every process, same queries), then ``--repeats`` timed searches of its
   own part alone (``index.ranked``, no
   collective);
4. reads its peak resident memory (``VmHWM`` of ``/proc/self/status``).

Reported per (N, P, B): the median latency of a distributed search (rank 0;
every rank ends the call in the same all-gather), the throughput B / latency,
the slowest rank's median local search (no collective), and the median
latency of the same distributed search over a part of one reference per
process (``collective``: the agreement header, the all-gather of the winners
and the exact merge, with a negligible search), as a share of the latency. Per (N, P): the load
and build times and every rank's peak memory. The answers (indices and
float32 scores of the largest batch) of every P are compared with those of
P = 1, bit for bit; a difference stops the script before anything is written.

On one machine the processes share its cores: with P processes each XLA CPU
client runs on the same cores, so the search latency cannot drop by P (it
measures the overhead of distribution); peak memory per process is the
quantity that scales. Results: a table on stdout,
``results/distributed/distributed_scaling.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "distributed"
FRAME = (86, 65)


def _peak_bytes() -> int | None:
    """This process's peak resident memory (``VmHWM``), or None where unknown."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


# --------------------------------------------------------------------------- one process


def worker(config_path: str) -> None:
    from flash_jax.search import distributed as dist

    cfg = json.loads(Path(config_path).read_text())
    rank, n_proc = dist.initialize(timeout_s=cfg["timeout_s"])
    import jax

    from flash_jax import ReferenceDatabase
    from flash_jax.bench.workload import generate_frames
    from flash_jax.database_file import database_size

    path = cfg["database"]
    t0 = time.perf_counter()
    part = ReferenceDatabase.load(path, refs=dist.process_slice(database_size(path)))
    load_s = time.perf_counter() - t0
    queries, _ = generate_frames(max(cfg["batches"]), cfg["density"], seed=1, stream=1)
    t0 = time.perf_counter()
    index = dist.DistributedIndex.from_database(part, layout=cfg["layout"])
    jax.block_until_ready(index.search(queries[:1]))  # the layout is on its device
    build_s = time.perf_counter() - t0
    # the same collectives around a one-reference part per process: their cost alone
    tiny = dist.DistributedIndex.build(part.packed[:1], offset=rank, frame_size=FRAME)
    rows = []
    for batch in cfg["batches"]:
        q = queries[:batch]
        tiny.search(q)  # compile
        overhead = []
        for _ in range(cfg["repeats"]):
            t0 = time.perf_counter()
            jax.block_until_ready(tiny.search(q))
            overhead.append(time.perf_counter() - t0)
        idx, score = index.search(q)  # compile
        total, local = [], []
        for _ in range(cfg["repeats"]):
            t0 = time.perf_counter()
            idx, score = jax.block_until_ready(index.search(q))
            total.append(time.perf_counter() - t0)
        if index.local is not None:
            index.local.ranked(q, k=1, rac=True)
            for _ in range(cfg["repeats"]):
                t0 = time.perf_counter()
                index.local.ranked(q, k=1, rac=True)
                local.append(time.perf_counter() - t0)
        rows.append(
            {
                "batch": batch,
                "search_s": statistics.median(total),
                "local_s": statistics.median(local) if local else 0.0,
                "collective_s": statistics.median(overhead),
            }
        )
    folder = Path(cfg["folder"])
    np.savez(folder / f"answer_{rank}.npz", idx=np.asarray(idx), score=np.asarray(score))
    record = {
        "rank": rank,
        "processes": n_proc,
        "rows": [int(part.ref_offset), int(part.ref_offset + len(part))],
        "load_s": load_s,
        "build_s": build_s,
        "batches": rows,
        "peak_bytes": _peak_bytes(),
    }
    (folder / f"rank_{rank}.json").write_text(json.dumps(record))


# --------------------------------------------------------------------------- the driver


def _database(n: int, density: int, cache: Path) -> Path:
    """The cached database file of ``n`` workload frames (written once, atomically)."""
    from flash_jax import FrameConfig, ReferenceDatabase
    from flash_jax.bench.workload import generate_frames

    path = cache / f"workload_{n}_d{density}.h5"
    if path.exists():
        return path
    cache.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    packed, _ = generate_frames(n, density, seed=0)
    config = FrameConfig(frame_size=FRAME, window_us="0.125ms")
    db = ReferenceDatabase.from_frames(packed, np.arange(n) * 125.0, config=config)
    db.save(path)
    print(f"  wrote {path} ({n:,} frames) in {time.perf_counter() - t0:.0f} s", flush=True)
    return path


def _run(path: Path, n_proc: int, args) -> tuple[list[dict], dict]:
    from flash_jax.search.distributed import launch_local

    with tempfile.TemporaryDirectory() as tmp:
        cfg = {
            "database": str(path),
            "batches": args.batches,
            "repeats": args.repeats,
            "density": args.density,
            "layout": args.layout,
            "timeout_s": args.timeout,
            "folder": tmp,
        }
        (Path(tmp) / "config.json").write_text(json.dumps(cfg))
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", f"{tmp}/config.json"]
        result = launch_local(cmd, n_proc, timeout_s=args.run_timeout, capture_stdout=True)
        if not result.ok:
            rank = result.failed or 0
            sys.exit(f"P={n_proc} failed (rank {rank}):\n{result.stderr[rank][-3000:]}")
        ranks = [json.loads((Path(tmp) / f"rank_{r}.json").read_text()) for r in range(n_proc)]
        answers = [dict(np.load(Path(tmp) / f"answer_{r}.npz")) for r in range(n_proc)]
    for r, ans in enumerate(answers[1:], 1):  # every rank got the same answer
        for key in ("idx", "score"):
            if ans[key].tobytes() != answers[0][key].tobytes():
                sys.exit(f"P={n_proc}: rank {r}'s {key} differ from rank 0's")
    return ranks, answers[0]


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(float(s)) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected sizes such as 1e6,5.8e6, got {text!r}")
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"sizes must be >= 1, got {text!r}")
    return sizes


def _ints(text: str) -> list[int]:
    try:
        values = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers such as 1,2, got {text!r}")
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"values must be >= 1, got {text!r}")
    return values


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=_sizes, default=[1_000_000, 5_800_000])
    p.add_argument("--processes", type=_ints, default=[1, 2])
    p.add_argument("--batches", type=_ints, default=[1, 16], help="query batch sizes")
    p.add_argument("--density", type=int, default=89, help="mean active pixels per frame")
    p.add_argument("--layout", default="dense", choices=["dense", "transposed", "hybrid"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--timeout", type=float, default=300.0, help="distributed runtime timeout")
    p.add_argument("--run-timeout", type=float, default=3600.0, help="bound on one run")
    p.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "flash_jax_dist")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--stem", default="distributed_scaling")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker is not None:
        worker(args.worker)
        return 0

    sys.path.insert(0, str(HERE))
    from _common import print_table, report, write_results

    from flash_jax.bench.machine import environment

    env = environment()  # before any run: the load average at the start
    rows, runs = [], []
    for n in args.sizes:
        path = _database(n, args.density, args.cache)
        baseline = None
        for n_proc in args.processes:
            print(f"N={n:,} P={n_proc} ...", flush=True)
            ranks, answer = _run(path, n_proc, args)
            if baseline is None:
                baseline = (n_proc, answer)
            else:
                for key in ("idx", "score"):
                    if answer[key].tobytes() != baseline[1][key].tobytes():
                        sys.exit(f"N={n}: P={n_proc}'s {key} differ from P={baseline[0]}'s")
            runs.append({"n_refs": n, "processes": n_proc, "ranks": ranks})
            peaks = [r["peak_bytes"] for r in ranks]
            for j, batch in enumerate(args.batches):
                search_s = ranks[0]["batches"][j]["search_s"]
                local_s = max(r["batches"][j]["local_s"] for r in ranks)
                collective_s = ranks[0]["batches"][j]["collective_s"]
                rows.append(
                    {
                        "N": n,
                        "P": n_proc,
                        "B": batch,
                        "latency_ms": 1e3 * search_s,
                        "queries_per_s": batch / search_s,
                        "local_ms": 1e3 * local_s,
                        "collective_ms": 1e3 * collective_s,
                        "collective_share": collective_s / search_s,
                        "load_s": max(r["load_s"] for r in ranks),
                        "build_s": max(r["build_s"] for r in ranks),
                        "peak_mib_per_process": "/".join(
                            "?" if b is None else f"{b / 2**20:.0f}" for b in peaks
                        ),
                        "identical_to_P1": True,
                    }
                )
    columns = list(rows[0])
    print_table(rows, columns)
    env["load_average_at_end"] = list(os.getloadavg())
    record = {"environment": env, "arguments": {k: str(v) for k, v in vars(args).items()},
              "rows": rows, "runs": runs}  # fmt: skip
    lines = [
        "# Distributed index: scaling with the process count",
        "",
        f"Machine: {env['processor']}, {env['cpu_count']} cores; load average at start "
        f"{env['load_average_at_start']}, at end {env['load_average_at_end']} (shared "
        "machine: timings are indicative, rerun on a quiet one).",
        f"Workload: {args.density} active pixels per 86x65 frame on average, layout "
        f"{args.layout}, median of {args.repeats} searches after a warm-up.",
        "",
        "| " + " | ".join(columns) + " |",
        "|" + "---|" * len(columns),
    ]
    for r in rows:
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values()]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "latency: one distributed search of B queries (rank 0); local: the slowest rank's "
        "search of its own part alone (no collective); collective: the same distributed "
        "search over a part of one reference per process (the agreement header, the "
        "all-gather of the winners and the merge, without the search), collective share = "
        "collective / latency; peak: VmHWM of each process (load + build + searches). "
        "Every P's answers equal P = 1's bit for bit (checked).",
        "",
    ]
    paths = write_results(args.out, args.stem, record, "\n".join(lines))
    report(paths)
    return 0


if __name__ == "__main__":
    sys.exit(main())
