"""``flash-vpr bench`` / ``experiments/throughput.py``: arguments, run, write."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from .machine import environment, measure_bandwidth
from .memory import LAYOUTS, build_peak_rss
from .report import add_ratios, markdown, measure_db_reads, plot, scaling, targets
from .study import Config, Study, has_faiss
from .workload import (
    DENSITIES,
    FRAME_BYTES,
    HEIGHT,
    METHODS,
    N_PIXELS,
    N_WORDS,
    OPS_PER_COMPARISON,
    PRIMARY_DENSITY,
    WIDTH,
    DisagreementError,
    density_range,
)

# --------------------------------------------------------------------------- entry point


def _int_list(text: str) -> list[int]:
    try:
        return [int(float(v)) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from err


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flash-vpr bench",
        description="Throughput study: Flash vs numpy, FAISS IndexBinaryFlat and a dense matmul "
        "(same data, same process, indices checked before timing).",
        epilog="Example: flash-vpr bench --quick   (or: python experiments/throughput.py --quick)",
    )
    p.add_argument("--quick", action="store_true",
                   help="N=1e4,1e5; B=1,64; density 170 (~1 min)")  # fmt: skip
    p.add_argument("--full", action="store_true", help="add N=5.8e6 (streamed in blocks)")
    p.add_argument("--out", type=Path, default=Path("results/throughput"), help="output folder")
    p.add_argument("--methods", default="flash,numpy,faiss,matmul",
                   help="comma-separated subset of " + ",".join(METHODS))  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--query-batch", type=int, default=256, help="flash_match query_batch")
    p.add_argument("--ref-chunk", type=int, default=512, help="prepare_refs ref_chunk")
    p.add_argument("--budget", type=float, default=60.0,
                   help="skip numpy/matmul combos estimated above this many seconds")  # fmt: skip
    p.add_argument("--faiss-budget", type=float, default=300.0,
                   help="the same for FAISS")  # fmt: skip
    p.add_argument(
        "--matmul-memory",
        type=float,
        default=None,
        help="bytes allowed for the unpacked database (default 40%% of free memory)",
    )
    # smaller knobs (tests, experiments)
    hidden = argparse.SUPPRESS
    p.add_argument("--sizes", type=_int_list, default=None, help=hidden)
    p.add_argument("--batches", type=_int_list, default=None,
                   help="query batch sizes (default 1,64,1024)")  # fmt: skip
    p.add_argument("--densities", type=_int_list, default=None, help=hidden)
    p.add_argument("--repeats", type=int, default=5, help=hidden)
    p.add_argument("--slow", type=float, default=2.0, help=hidden)
    p.add_argument("--block", type=int, default=1_000_000, help=hidden)
    p.add_argument("--heavy", type=float, default=5e6, help=hidden)
    p.add_argument("--check-queries", type=int, default=8, help=hidden)
    p.add_argument("--bandwidth-bytes", type=float, default=2 << 30, help=hidden)
    p.add_argument("--memory-sizes", type=_int_list, default=None,
                   help="N at which to measure each layout's build peak RSS, in a child "
                   "process (default 1e6; 1e5 with --quick; 0 = skip)")  # fmt: skip
    p.add_argument("--peak-words-per-s", type=float, default=None,
                   help="this machine's peak uint32 AND+popcount+add words per second (e.g. "
                   "from the CPU's vector width and clock), drawn on the roofline; "
                   "default: no peak line (none is assumed)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help=hidden)
    return p


def config_from_args(args) -> Config:
    if args.quick:
        sizes, batches, densities = [10_000, 100_000], [1, 64], [PRIMARY_DENSITY]
    else:
        sizes, batches, densities = [10_000, 100_000, 1_000_000], [1, 64, 1024], list(DENSITIES)
    if args.full:
        sizes = sizes + [5_800_000]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(methods) - set(METHODS))
    if unknown or "flash" not in methods:
        raise SystemExit(f"flash-vpr bench: --methods must include flash and be among "
                         f"{', '.join(METHODS)}; got {args.methods!r}")  # fmt: skip
    cfg = Config(
        sizes=sorted(args.sizes or sizes),
        batches=sorted(args.batches or batches),
        densities=args.densities or densities,
        methods=methods,
        repeats=max(1, args.repeats),
        slow_s=args.slow,
        block=args.block,
        seed=args.seed,
        check_queries=max(1, args.check_queries),
        budget_s=args.budget,
        faiss_budget_s=args.faiss_budget,
        heavy=args.heavy,
        matmul_memory=None if args.matmul_memory is None else int(args.matmul_memory),
        bandwidth_bytes=int(args.bandwidth_bytes),
        query_batch=args.query_batch,
        ref_chunk=args.ref_chunk,
        out=args.out,
        quiet=args.quiet,
    )
    bad = [n for n in cfg.sizes + cfg.batches if n < 1]
    if bad or cfg.block < 1:
        raise SystemExit(f"flash-vpr bench: sizes, batches and --block must be >= 1, got {bad}")
    return cfg


def memory_sizes(args) -> list[int]:
    """The N of the build-memory measurement (``--memory-sizes``; 0 skips it)."""
    if args.memory_sizes is not None:
        return [n for n in args.memory_sizes if n > 0]
    return [100_000] if args.quick else [1_000_000]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study; returns the exit status (0, or 1 when a peer disagrees)."""
    args = build_parser().parse_args(None if argv is None else list(argv))
    if args.memory_sizes is not None and any(n < 0 for n in args.memory_sizes):
        raise SystemExit(f"flash-vpr bench: --memory-sizes must be >= 0, got {args.memory_sizes}")
    cfg = config_from_args(args)
    t_start = time.perf_counter()
    env = environment()
    globals()["_LOAD_AT_START"] = env["load_average_at_start"]
    print(
        f"flash-vpr bench: jax {env['jax']} backend={env['backend']} devices={env['devices']} "
        f"cpus={env['cpu_count']} numpy {env['numpy']} "
        f"faiss {env['faiss']['version'] if env['faiss'] else 'NOT INSTALLED (peer skipped)'}",
        flush=True,
    )
    if env["backend"] != "cpu":
        cfg.notes.append(
            "numpy and FAISS run on the host CPU; flash and matmul on "
            f"{env['devices'][0]} (their time includes the host -> device copy of the queries)."
        )
    if "faiss" in cfg.methods and not has_faiss():
        cfg.notes.append("faiss is not installed: the FAISS peer and its ratios are missing.")
    bw = measure_bandwidth(cfg.bandwidth_bytes)
    print(f"streaming read: {bw['streaming_B_per_s'] / 1e9:.1f} GB/s", flush=True)
    study = Study(cfg)
    study.bandwidth = bw["streaming_B_per_s"]
    print(f"L3: {study.l3} bytes ({study.l3_source})", flush=True)
    db_read_s = measure_db_reads(cfg.sizes, cfg.block)
    memory = []
    for n in memory_sizes(args):
        for layout in LAYOUTS:
            row = build_peak_rss(n, layout, density=PRIMARY_DENSITY, seed=cfg.seed)
            memory.append(row)
            print(
                f"build {layout:>10} N={n:,}: peak RSS {row['peak_rss'] / 2**30:.2f} GiB "
                f"({row['excess_over_packed']:.2f}x the packed database above it) "
                f"in {row['build_s']:.1f} s",
                flush=True,
            )
    try:
        study.run()
    except DisagreementError as err:
        print(f"flash-vpr bench: peers disagree, nothing written: {err}", file=sys.stderr)
        return 1
    rows = study.rows
    add_ratios(rows)
    lo, hi = density_range(PRIMARY_DENSITY)
    report = {
        "environment": env,
        "bandwidth": bw,
        "cache": {
            "l3_bytes": study.l3,
            "source": study.l3_source,
            "l3_frames": None if study.l3 is None else study.l3 // FRAME_BYTES,
        },
        "workload": {
            "description": (
                f"packed {WIDTH}x{HEIGHT} frames ({N_PIXELS} px, {N_WORDS} uint32 words, "
                f"{FRAME_BYTES} B); per frame c distinct active pixels, c uniform in "
                f"[d - d//2, d + d//2] (d={PRIMARY_DENSITY}: {lo}..{hi}); seed {cfg.seed}; "
                f"queries independent of the references; N > {cfg.block:,} streamed in blocks."
            ),
            "sizes": cfg.sizes,
            "batches": cfg.batches,
            "densities": {d: DENSITIES.get(d, "custom") for d in cfg.densities},
            "seed": cfg.seed,
            "frame_size": [WIDTH, HEIGHT],
            "n_words": N_WORDS,
            "frame_bytes": FRAME_BYTES,
            "int_ops_per_comparison": OPS_PER_COMPARISON,
            "flash_options": study.options,
            "repeats": cfg.repeats,
            "slow_s": cfg.slow_s,
            "block": cfg.block,
            "check_queries": cfg.check_queries,
        },
        "methods": {m: METHODS[m] for m in cfg.methods},
        "results": rows,
        "db_read_s": {int(k): v for k, v in db_read_s.items()},
        "memory": memory,
        "scaling": scaling(rows),
        "peak_words_per_s": args.peak_words_per_s,
        "targets": targets(rows, db_read_s),
        "skipped": cfg.skipped,
        "notes": cfg.notes
        + [
            f"process peak RSS {_ru_maxrss() / 2**30:.2f} GiB; "
            f"wall time {time.perf_counter() - t_start:.0f} s",
            f"load average at start {_load()}, at end {_load(os.getloadavg())} "
            "(1/5/15 min; other processes on the machine distort timings)",
        ],
    }
    cfg.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(cfg.out / "throughput.json") as tmp:
        tmp.write_text(json.dumps(report, indent=1, default=_json_default) + "\n")
    with atomic_path(cfg.out / "throughput.md") as tmp:
        tmp.write_text(markdown(report))
    plot(report, cfg.out / "throughput.png")
    print(markdown(report))
    print(f"wrote {cfg.out}/throughput.json, throughput.md, throughput.png", flush=True)
    return 0


def _load(values=None) -> str:
    if values is None:
        values = globals().get("_LOAD_AT_START") or os.getloadavg()
    return "/".join(f"{v:.1f}" for v in values)


def _ru_maxrss() -> int:
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _json_default(obj):
    if isinstance(obj, np.integer | np.floating | np.bool_):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")
