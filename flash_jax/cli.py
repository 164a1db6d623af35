"""``flash-vpr``: the command-line interface.

Commands (``flash-vpr COMMAND --help`` for each)::

    flash-vpr demo                       # synthetic two-traverse demo, all methods
    flash-vpr index EVENTS --window 0.125ms --out db.h5
    flash-vpr query db.h5 EVENTS --out matches.csv
    flash-vpr eval --dataset synthetic --windows 0.125ms,1ms --methods flash,sad
    flash-vpr stats EVENTS --windows 15.625us,0.125ms,1ms
    flash-vpr bench --quick

Errors are printed as one line (``flash-vpr: error: ...``) with exit code 1
(2 for usage errors); ``--debug`` shows the traceback. Output files are
written atomically, so a failed command leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DEMO_WINDOWS = ("0.125ms", "0.5ms", "2ms", "10ms")
PAPER_WINDOWS = ("15.625us", "31.25us", "62.5us", "0.125ms", "0.25ms", "0.5ms", "0.75ms", "1ms")


class CliError(Exception):
    """An error to report as one line."""


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 86x65, got {text!r}")


def _window(text: str) -> str:
    from .windows import as_window_us

    try:
        as_window_us(text.strip())
    except (ValueError, TypeError) as err:
        raise argparse.ArgumentTypeError(str(err))
    return text.strip()


def _windows(text: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError("give at least one window, e.g. 0.125ms,1ms")
    return [_window(item) for item in items]


def _methods(text: str) -> list[str]:
    from .methods import METHODS

    items = [t.strip() for t in text.split(",") if t.strip()]
    if items == ["all"]:
        return list(METHODS)
    unknown = [m for m in items if m not in METHODS]
    if unknown or not items:
        raise argparse.ArgumentTypeError(
            f"unknown method(s) {unknown}; choose from {list(METHODS)}"
        )
    return items


def _load(path, sensor_size, fmt):
    from .readers import load_events

    return load_events(path, format=fmt, sensor_size=sensor_size)


def _print_table(rows, columns):
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(w) for c, w in zip(columns, widths, strict=True)))


def _fmt(value) -> str:
    if isinstance(value, float):
        return "nan" if value != value else f"{value:.4g}"
    return str(value)


# --------------------------------------------------------------------------- commands


def cmd_index(args) -> int:
    from .database import ReferenceDatabase

    ef = _load(args.events, args.sensor_size, args.format)
    db = ReferenceDatabase.from_events(
        ef.events,
        args.window,
        sensor_size=ef.sensor_size,
        frame_size=args.frame_size,
        metadata={"source": str(args.events)},
    )
    if len(db) == 0:
        raise CliError(f"{args.events} holds no complete {args.window} window")
    db.save(args.out)
    print(
        f"indexed {len(ef.events):,} events into {len(db):,} reference frames "
        f"({db.config.describe()}) -> {args.out}"
    )
    return 0


def cmd_query(args) -> int:
    from .atomic import atomic_path
    from .database import ReferenceDatabase

    db = ReferenceDatabase.load(args.database)
    ef = _load(args.events, args.sensor_size or db.config.sensor_size, args.format)
    idx, score, starts = db.match_events(ef.events, rac=not args.no_rac, layout=args.layout)
    if len(idx) == 0:
        raise CliError(f"{args.events} holds no complete query window")
    with atomic_path(args.out) as tmp, open(tmp, "w") as f:
        cols = ["query", "t_start_us", "match", "score", "ref_t_start_us"]
        if db.positions is not None:
            cols += [f"ref_position_{j}" for j in range(db.positions.shape[1])]
        f.write(",".join(cols) + "\n")
        for q in range(len(idx)):
            r = int(idx[q])
            vals = [
                str(q),
                repr(float(starts[q])),
                str(r),
                f"{float(score[q]):.6g}",
                repr(float(db.times_us[r])),
            ]
            if db.positions is not None:
                vals += [repr(float(v)) for v in db.positions[r]]
            f.write(",".join(vals) + "\n")
    print(f"matched {len(idx):,} query windows against {len(db):,} references -> {args.out}")
    return 0


def cmd_stats(args) -> int:
    from .metrics import event_statistics
    from .plots import event_statistics_markdown

    ef = _load(args.events, args.sensor_size, args.format)
    rows = event_statistics(
        ef.events, args.windows, sensor_size=ef.sensor_size, frame_size=args.frame_size
    )
    print(event_statistics_markdown(rows))
    if args.out:
        from .evaluation import save_table

        save_table(rows, args.out)
        print(f"-> {args.out}")
    return 0


def _traverses(args):
    from .datasets import load_traverse

    if args.dataset == "synthetic":
        names = (args.reference or f"{args.preset}-ref", args.query or f"{args.preset}-query")
        kw = {"duration_s": args.duration}
        root = args.cache
    else:
        if not (args.root and args.reference and args.query):
            raise CliError(f"--dataset {args.dataset} needs --root, --reference and --query")
        names, kw, root = (args.reference, args.query), {}, args.root
    return tuple(load_traverse(args.dataset, name, root=root, **kw) for name in names)


_DEFAULT_TOLERANCE = {"metres": 0.5, "latlon": 70.0, "percent": 2.0, "frame": 2.0}


def _run_evaluation(args, windows, methods, out: Path) -> int:
    from tqdm import tqdm

    from .evaluation import QuerySubset, evaluate, save_table
    from .plots import plot_recall_vs_window, plot_tcm_cdf

    print(f"loading traverses ({args.dataset}) ...", flush=True)
    ref, qry = _traverses(args)
    tol = args.tolerance if args.tolerance is not None else _DEFAULT_TOLERANCE[ref.positions.kind]
    margin = args.margin if args.margin is not None else (0.5 if args.dataset == "synthetic" else 0)
    if args.max_queries is not None:
        subset = QuerySubset(step=args.query_step, max_queries=args.max_queries, margin_s=margin)
    else:
        subset = QuerySubset(
            step=args.query_step, blocks=args.blocks, block_size=args.block_size, margin_s=margin
        )
    bar = tqdm(total=len(windows) * len(methods), unit="run", desc="evaluating")

    def progress(label):
        bar.set_postfix_str(label)
        bar.update()

    try:
        result = evaluate(
            ref,
            qry,
            windows=windows,
            methods=methods,
            tolerance=tol,
            query_subset=subset,
            progress=progress,
        )
    finally:
        bar.close()
    print(
        f"reference {ref.name}: {len(ref.events):,} events; query {qry.name}: "
        f"{len(qry.events):,} events; tolerance {tol:g} ({ref.positions.kind})"
    )
    _print_table(
        result.rows,
        [
            "method",
            "window_ms",
            "recall@1",
            "recall@5",
            "tcm_cdf@1ms",
            "n_ref",
            "n_query",
            "seconds",
        ],
    )
    out.mkdir(parents=True, exist_ok=True)  # only once there is something to write
    save_table(result.rows, out / "results.csv")
    save_table(result.rows, out / "results.json")
    plot_recall_vs_window(
        result.rows,
        path=out / "recall_vs_window.png",
        title=f"Recall@1 vs window ({ref.name} vs {qry.name})",
    )
    w0 = min(float(r["window_us"]) for r in result.rows)
    curves = {m: c for (m, w), c in result.correct.items() if w == w0}
    step = next(r["query_step"] for r in result.rows if r["window_us"] == w0)
    plot_tcm_cdf(
        curves,
        window_us=w0 * step,
        path=out / "tcm_cdf.png",
        title=f"TCM CDF at {w0 / 1000:g} ms windows",
    )
    print(f"wrote results.csv, results.json, recall_vs_window.png, tcm_cdf.png to {out}/")
    return 0


def cmd_demo(args) -> int:
    args.dataset, args.reference, args.query = "synthetic", None, None
    windows = list(DEMO_WINDOWS[:2] if args.quick else DEMO_WINDOWS)
    from .methods import METHODS

    methods = ["flash", "flash-norac", "zoom", "sad"] if args.quick else list(METHODS)
    return _run_evaluation(args, windows, methods, Path(args.out))


def cmd_eval(args) -> int:
    return _run_evaluation(args, args.windows, args.methods, Path(args.out))


def cmd_bench(args) -> int:
    from .bench import main as bench_main

    return bench_main(args.bench_args)


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flash-vpr",
        description="Flash: sub-millisecond visual place recognition with event cameras.",
        epilog="Example: flash-vpr demo   (synthetic data, no download, a few minutes on 2 cores)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def add(name, help_, example, func):
        p = sub.add_parser(
            name,
            help=help_,
            description=f"{help_}\n\nExample:\n  {example}",
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        p.add_argument(
            "--debug",
            action="store_true",
            default=argparse.SUPPRESS,
            help="show tracebacks on errors",
        )
        p.set_defaults(func=func)
        return p

    def event_options(p):
        p.add_argument(
            "--sensor-size",
            type=_size,
            default=None,
            help="sensor WIDTHxHEIGHT (needed for formats that do not store it)",
        )
        p.add_argument("--format", default=None, help="event file format (default: detect)")

    def eval_options(p):
        p.add_argument(
            "--preset",
            default="indoor",
            choices=["indoor", "outdoor"],
            help="synthetic preset (default indoor, QCR-like)",
        )
        p.add_argument(
            "--duration", type=float, default=None, help="synthetic traverse length in seconds"
        )
        p.add_argument(
            "--cache",
            default=str(Path.home() / ".cache" / "flash_jax"),
            help="cache folder for simulated traverses",
        )
        p.add_argument(
            "--tolerance",
            type=float,
            default=None,
            help="ground-truth tolerance (default: 0.5 m synthetic, 70 m Brisbane, 2 %% QCR)",
        )
        p.add_argument(
            "--blocks",
            type=int,
            default=10,
            help="evaluate this many runs of consecutive query windows, evenly "
            "spread over the traverse (default 10; runs keep TCM meaningful)",
        )
        p.add_argument(
            "--block-size", type=int, default=32, help="query windows per run (default 32)"
        )
        p.add_argument(
            "--max-queries",
            type=int,
            default=None,
            help="instead of runs: at most this many evenly spaced queries",
        )
        p.add_argument("--query-step", type=int, default=1, help="evaluate every k-th query")
        p.add_argument(
            "--margin",
            type=float,
            default=None,
            help="seconds of the query traverse left out at each end (default 0.5 "
            "on synthetic: its short route makes the first 0.5 m a free hit "
            "for the tie rule's answer 'reference 0'; 0 on real data)",
        )

    p = add(
        "demo",
        "Simulate the synthetic two-traverse dataset and evaluate every method.",
        "flash-vpr demo --out flash_vpr_demo",
        cmd_demo,
    )
    p.add_argument("--out", default="flash_vpr_demo", help="output folder")
    p.add_argument("--quick", action="store_true", help="2 windows and 4 methods (~1 min)")
    eval_options(p)

    p = add(
        "index",
        "Build a reference database from an event file.",
        "flash-vpr index ref.parquet --window 0.125ms --sensor-size 346x260 --out db.h5",
        cmd_index,
    )
    p.add_argument("events", help="event file (aedat4, parquet, bag, h5, txt, npy, npz)")
    p.add_argument(
        "--window", type=_window, required=True, help="window duration with unit: 125us, 0.125ms"
    )
    p.add_argument("--frame-size", type=_size, default=(86, 65), help="frame WxH (default 86x65)")
    p.add_argument("--out", required=True, help="database file (.h5)")
    event_options(p)

    p = add(
        "query",
        "Match every window of an event file against a database.",
        "flash-vpr query db.h5 query.parquet --out matches.csv",
        cmd_query,
    )
    p.add_argument("database", help="database file from 'flash-vpr index'")
    p.add_argument("events", help="query event file")
    p.add_argument("--out", required=True, help="CSV of matches")
    p.add_argument("--no-rac", action="store_true", help="disable Reference Activity Compensation")
    p.add_argument(
        "--layout",
        choices=("dense", "transposed", "auto"),
        default="dense",
        help="search layout: the dense kernel (default), the transposed index (fast for sparse, "
        "sub-ms windows; built on the fly, ~10 s per 10^6 references) or auto (per batch); "
        "all give the same matches",
    )
    event_options(p)

    p = add(
        "eval",
        "Evaluate methods on a reference/query traverse pair.",
        "flash-vpr eval --dataset qcr --root ~/data/qcr --reference <traverse-a> "
        "--query <traverse-b> --windows 0.125ms,1ms --methods flash,sad",
        cmd_eval,
    )
    p.add_argument("--dataset", default="synthetic", choices=["synthetic", "brisbane", "qcr"])
    p.add_argument("--root", default=None, help="dataset folder (brisbane, qcr)")
    p.add_argument("--reference", default=None, help="reference traverse name")
    p.add_argument("--query", default=None, help="query traverse name")
    p.add_argument(
        "--windows",
        type=_windows,
        default=list(DEMO_WINDOWS),
        help="comma-separated windows with units",
    )
    p.add_argument(
        "--methods",
        type=_methods,
        default=["flash", "flash-norac", "zoom", "sad"],
        help="comma-separated method names, or 'all'",
    )
    p.add_argument("--out", default="flash_vpr_eval", help="output folder")
    eval_options(p)

    p = add(
        "stats",
        "Mean events and active pixels per window (the paper's table).",
        "flash-vpr stats recording.aedat4 --windows 15.625us,0.125ms,1ms",
        cmd_stats,
    )
    p.add_argument("events", help="event file")
    p.add_argument("--windows", type=_windows, default=list(PAPER_WINDOWS))
    p.add_argument("--frame-size", type=_size, default=(86, 65))
    p.add_argument("--out", default=None, help="optional CSV/JSON of the table")
    event_options(p)

    p = add(
        "bench",
        "Throughput study of the kernel against numpy, FAISS and a dense matmul.",
        "flash-vpr bench --quick",
        cmd_bench,
    )
    p.add_argument(
        "bench_args",
        nargs=argparse.REMAINDER,
        help="options passed to the benchmark (see flash-vpr bench --help)",
    )
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    rest = [a for a in argv if a != "--debug"]
    if rest[:1] == ["bench"] and any(h in rest[1:] for h in ("-h", "--help")):
        # the benchmark has its own options: show them, not the wrapper's
        from .bench import main as bench_main

        return bench_main(rest[1:])
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("flash-vpr: interrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, TypeError, FileNotFoundError, OSError, ImportError) as err:
        if args.debug:
            raise
        print(f"flash-vpr: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
