"""``flash-vpr``: the command-line interface.

Commands (``flash-vpr COMMAND --help`` for each)::

    flash-vpr demo                       # synthetic two-traverse demo, all methods
    flash-vpr index EVENTS --window 0.125ms --out db.h5
    flash-vpr query db.h5 EVENTS --out matches.csv
    flash-vpr query db.h5 EVENTS --out matches.csv --processes 2   # the map over 2 processes
    flash-vpr localize db.h5 EVENTS --window 0.125ms --speed max --out estimates.csv
    flash-vpr eval --dataset synthetic --windows 0.125ms,1ms --methods flash,sad
    flash-vpr stats EVENTS --windows 15.625us,0.125ms,1ms
    flash-vpr bench --quick

Errors are printed as one line (``flash-vpr: error: ...``) with exit code 1
(2 for usage errors); ``--debug`` shows the traceback. Output files are
written atomically, so a failed command leaves nothing half-written; output
paths are checked before any work starts. Ctrl-C (SIGINT) and SIGTERM stop
every command with exit code 130 / 143 and leave a previous output file
untouched, even when Python delivers the signal inside a garbage-collection
callback (see :func:`flash_jax.atomic.interrupt_guard`) or while flash_jax is
imported: :mod:`flash_jax.import_signals` records signals from the first
line of the package's import, and in this command hands them to the guard.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: Windows of every method in ``flash-vpr demo`` (and the ``eval`` default). The default
#: pair is 60 s (chance Recall@1 < 2 %): at 0.125 ms its count-frame database would take
#: 2.7 GB (480,000 windows of 86x65 uint8 counts), so the count baselines start at 1 ms.
DEMO_WINDOWS = ("1ms", "2ms", "10ms")
#: The sub-ms windows of ``flash-vpr demo``, for :data:`DEMO_SUBMS_METHODS` only: their
#: packed database is 32x smaller than counts (175 uint32 words = 700 B per 86x65 frame).
DEMO_SUBMS_WINDOWS = ("0.125ms", "0.25ms", "0.5ms")
DEMO_SUBMS_METHODS = ("flash", "flash-norac")
PAPER_WINDOWS = ("15.625us", "31.25us", "62.5us", "0.125ms", "0.25ms", "0.5ms", "0.75ms", "1ms")


class CliError(Exception):
    """An error to report as one line."""


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        size = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 86x65, got {text!r}")
    if min(size) < 1:
        raise argparse.ArgumentTypeError(f"sizes must be positive, got {text!r}")
    return size


def _check_output_file(path, option: str) -> None:
    """CliError unless ``path`` can become a file: checked before any work starts."""
    import os

    text = str(path)
    if not text.strip():
        raise CliError(f"{option} is empty; give a file name")
    p = Path(text)
    if p.is_dir() or text.endswith(("/", os.sep)):
        raise CliError(f"{option} {text} is a folder; give a file name")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise CliError(f"cannot write {option} {text}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CliError(f"cannot write {option} {text}: folder {folder} is not writable")


def _check_output_folder(path, option: str) -> None:
    """CliError unless ``path`` is, or can be created as, a writable folder."""
    import os

    p = Path(str(path))
    if p.exists() and not p.is_dir():
        raise CliError(f"{option} {p} is a file; give a folder")
    existing = p
    while not existing.exists():  # the nearest existing ancestor must take new entries
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise CliError(f"cannot create {option} {p}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise CliError(f"cannot write {option} {p}: {existing} is not writable")


def _frame_config(sensor_size, frame_size, window="1us"):
    """The one frame-size check of every command (frames can only downsample)."""
    from .frames import FrameConfig

    return FrameConfig(sensor_size=sensor_size, frame_size=frame_size, window_us=window)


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


def _pairs(text: str) -> list[tuple[str, str]]:
    out = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        parts = item.split(":")
        if len(parts) != 2 or not all(p.strip() for p in parts):
            raise argparse.ArgumentTypeError(f"expected REF:QUERY pairs, got {item!r}")
        out.append((parts[0].strip(), parts[1].strip()))
    if not out:
        raise argparse.ArgumentTypeError("give at least one REF:QUERY pair")
    return out


def _sync_start(text: str) -> dict[str, str]:
    from decimal import Decimal, InvalidOperation

    out = {}
    for item in (t.strip() for t in text.split(",") if t.strip()):
        name, sep, value = item.partition("=")
        try:
            ok = bool(sep and name.strip()) and Decimal(value.strip()).is_finite()
        except InvalidOperation:
            ok = False
        if not ok:
            raise argparse.ArgumentTypeError(f"expected NAME=UNIX_SECONDS, got {item!r}")
        out[name.strip()] = value.strip()
    return out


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
    from .atomic import check_interrupted
    from .database import ReferenceDatabase

    _check_output_file(args.out, "--out")
    if args.sensor_size is not None:
        _frame_config(args.sensor_size, args.frame_size, args.window)  # before reading
    ef = _load(args.events, args.sensor_size, args.format)
    check_interrupted()
    db = ReferenceDatabase.from_events(
        ef.events,
        args.window,
        sensor_size=ef.sensor_size,
        frame_size=args.frame_size,
        metadata={"source": str(args.events)},
    )
    if len(db) == 0:
        raise CliError(f"{args.events} holds no complete {args.window} window")
    check_interrupted()
    db.save(args.out)
    print(
        f"indexed {len(ef.events):,} events into {len(db):,} reference frames "
        f"({db.config.describe()}) -> {args.out}"
    )
    return 0


def cmd_query(args) -> int:
    import os

    from .database import ReferenceDatabase
    from .search.distributed import ENV_COORDINATOR

    _check_output_file(args.out, "--out")
    if args.processes is not None and args.processes < 1:
        raise CliError(f"--processes must be >= 1, got {args.processes}")
    if args.distributed or os.environ.get(ENV_COORDINATOR):
        return _query_worker(args)
    if args.processes is not None and args.processes > 1:
        return _query_launch(args)
    db = ReferenceDatabase.load(args.database)
    _check_query_sensor(args, db)
    ef = _load(args.events, args.sensor_size or db.config.sensor_size, args.format)
    # the events' sensor reaches the framing: another sensor is refused, never re-gridded
    idx, score, starts = db.match_events(
        ef.events, rac=not args.no_rac, layout=args.layout, sensor_size=ef.sensor_size
    )
    if len(idx) == 0:
        raise CliError(f"{args.events} holds no complete query window")
    positions = None if db.positions is None else db.positions[idx]
    _write_matches(args.out, idx, score, starts, db.times_us[idx], positions)
    print(f"matched {len(idx):,} query windows against {len(db):,} references -> {args.out}")
    return 0


def _check_query_sensor(args, db) -> None:
    if args.sensor_size is not None and tuple(args.sensor_size) != db.config.sensor_size:
        w, h = db.config.sensor_size
        raise CliError(
            f"--sensor-size {args.sensor_size[0]}x{args.sensor_size[1]} differs from the "
            f"{w}x{h} sensor the database {args.database} was built from"
        )


def _write_matches(out, idx, score, starts, ref_times, ref_positions) -> None:
    """The matches CSV of ``flash-vpr query``, written atomically."""
    from .atomic import atomic_path

    with atomic_path(out) as tmp, open(tmp, "w") as f:
        cols = ["query", "t_start_us", "match", "score", "ref_t_start_us"]
        if ref_positions is not None:
            cols += [f"ref_position_{j}" for j in range(ref_positions.shape[1])]
        f.write(",".join(cols) + "\n")
        for q in range(len(idx)):
            vals = [
                str(q),
                repr(float(starts[q])),
                str(int(idx[q])),
                f"{float(score[q]):.6g}",
                repr(float(ref_times[q])),
            ]
            if ref_positions is not None:
                vals += [repr(float(v)) for v in ref_positions[q]]
            f.write(",".join(vals) + "\n")


def _query_launch(args) -> int:
    """``--processes N`` on one machine: N local processes of one distributed query."""
    from .search.distributed import launch_local

    command = [sys.executable, "-m", "flash_jax.cli"] + (["--debug"] if args.debug else [])
    command += ["query", str(args.database), str(args.events), "--out", str(args.out)]
    command += ["--layout", args.layout, "--timeout", repr(args.timeout)]
    command += ["--processes", str(args.processes)] + (["--no-rac"] if args.no_rac else [])
    if args.sensor_size is not None:
        command += ["--sensor-size", f"{args.sensor_size[0]}x{args.sensor_size[1]}"]
    if args.format is not None:
        command += ["--format", args.format]
    result = launch_local(command, args.processes, capture_stdout=True)
    if not result.ok:
        rank = result.failed
        if rank is None:
            raise CliError(f"the {args.processes} query processes did not finish")
        lines = [ln for ln in result.stderr[rank].splitlines() if ln.strip()]
        said = [ln for ln in lines if ln.startswith("flash-vpr: error: ")]
        why = said[-1][len("flash-vpr: error: ") :] if said else (lines[-1] if lines else "")
        code = result.returncodes[rank]
        raise CliError(
            f"process {rank} of {args.processes} failed first (exit {code}), the others were "
            f"stopped: {why or 'no message'}"
        )
    for line in result.stdout[0].splitlines():
        if not line.startswith("[Gloo]"):  # the collectives' connection notices
            print(line)
    return 0


def _query_worker(args) -> int:
    """One process of a distributed query: its part of the database, every query."""
    import os

    from .search import distributed as dist

    rank, n = dist.initialize(timeout_s=args.timeout)
    try:
        if args.processes is not None and args.processes != n:
            raise CliError(f"--processes {args.processes} but the distributed run has {n}")
        return _query_part(args, dist, rank, n)
    except Exception as err:
        if args.debug:
            raise
        kind = "" if isinstance(err, USER_ERRORS) else f"internal error ({type(err).__name__}) "
        print(f"flash-vpr: error: {kind}{_one_line(err)}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(1)  # not JAX's shutdown barrier, which waits for the peers (up to --timeout)


def _query_part(args, dist, rank: int, n: int) -> int:
    import numpy as np

    from .database import ReferenceDatabase
    from .database_file import database_size

    rows = dist.process_slice(database_size(args.database))
    part = ReferenceDatabase.load(args.database, refs=rows)
    _check_query_sensor(args, part)
    ef = _load(args.events, args.sensor_size or part.config.sensor_size, args.format)
    packed, starts = part.query_frames(ef.events, sensor_size=ef.sensor_size)
    if len(packed) == 0:
        raise CliError(f"{args.events} holds no complete query window")
    layout = "hybrid" if args.layout == "auto" else args.layout
    index = dist.DistributedIndex.from_database(part, layout=layout)
    idx, score = index.search(packed, rac=not args.no_rac)
    idx = np.asarray(idx)
    times = index.take(part.times_us, idx)
    positions = None if part.positions is None else index.take(part.positions, idx)
    if rank == 0:
        _write_matches(args.out, idx, np.asarray(score), starts, times, positions)
        print(
            f"matched {len(idx):,} query windows against {index.n_refs:,} references "
            f"({n} processes) -> {args.out}"
        )
    return 0


def _speed(text: str) -> float | None:
    if text.strip().lower() == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(
            f"--speed must be a positive number or 'max', got {text!r}"
        )
    return value


def _localize_status(stats, est) -> str:
    where = "-" if est is None else f"ref {est.index}"
    if est is not None and est.position is not None:
        where += " at (" + ", ".join(f"{v:.4g}" for v in est.position) + ")"
    return (
        f"{stats.windows:,} windows  {stats.windows_per_s:,.0f} windows/s  "
        f"real-time x{stats.real_time_factor:.3g}  latency p50 {stats.latency_p50_s * 1e3:.3g} ms "
        f"p99 {stats.latency_p99_s * 1e3:.3g} ms  {where}"
    )


def cmd_localize(args) -> int:
    import time

    from .atomic import atomic_path
    from .database import ReferenceDatabase
    from .frames import FrameConfig
    from .online import Localizer, event_chunks, paced_packets

    _check_output_file(args.out, "--out")
    db = ReferenceDatabase.load(args.database)
    chunks, sensor = event_chunks(
        args.events, sensor_size=args.sensor_size or db.config.sensor_size, format=args.format
    )
    config = FrameConfig(
        sensor_size=sensor,
        frame_size=db.config.frame_size,
        window_us=args.window or db.config.window_us,
    )
    loc = Localizer(db, frame_config=config, rac=not args.no_rac, layout=args.layout)
    cols = ["window", "t_start_us", "match", "score", "empty", "active_pixels", "latency_ms"]
    cols += ["ref_t_start_us"]
    n_pos = 0 if db.positions is None else db.positions.shape[1]
    cols += [f"position_{j}" for j in range(n_pos)]
    live = sys.stderr.isatty()
    interrupted, last, shown = False, None, 0.0

    def write(f, ests):
        nonlocal last
        for e in ests:
            vals = [str(e.window), repr(e.t_start_us), str(e.index), f"{e.score:.6g}"]
            vals += [str(int(e.empty)), str(e.active_pixels), f"{e.latency_s * 1e3:.4g}"]
            if e.empty:
                vals += [""] * (1 + n_pos)
            else:
                last = e
                vals.append(repr(float(db.times_us[e.index])))
                vals += [repr(float(v)) for v in (e.position if n_pos else ())]
            f.write(",".join(vals) + "\n")

    with atomic_path(args.out) as tmp, open(tmp, "w") as f:
        f.write(",".join(cols) + "\n")
        try:  # Ctrl-C stops the stream; what was computed is kept and the file completed
            for packet in paced_packets(chunks, packet_us=args.packet, speed=args.speed):
                write(f, loc.push(packet))
                if live and time.perf_counter() - shown > 0.5:
                    shown = time.perf_counter()
                    print("\r" + _localize_status(loc.stats(), last), end="", file=sys.stderr)
            write(f, loc.flush())
        except KeyboardInterrupt:
            interrupted = True
    s = loc.stats()
    if live:  # the final status, then a newline
        print("\r" + _localize_status(s, last), file=sys.stderr)
    if interrupted:
        print(f"interrupted: kept the {s.estimates:,} estimates computed so far")
    if s.windows == 0:
        print(f"{args.events} holds no complete {config.window_us} us window")
    print(
        f"localized {s.windows:,} windows ({s.searched:,} searched, {s.empty_windows:,} empty, "
        f"{s.skipped_empty:,} skipped) of {s.stream_s:.4g} s of stream in {s.busy_s:.4g} s: "
        f"{s.windows_per_s:,.0f} windows/s, real-time factor {s.real_time_factor:.3g}, latency "
        f"p50 {s.latency_p50_s * 1e3:.3g} ms, p99 {s.latency_p99_s * 1e3:.3g} ms -> {args.out}"
    )
    return 130 if interrupted else 0


def cmd_stats(args) -> int:
    from .metrics import event_statistics
    from .plots import event_statistics_markdown

    if args.out is not None:
        _check_output_file(args.out, "--out")
    if args.sensor_size is not None:
        _frame_config(args.sensor_size, args.frame_size)
    ef = _load(args.events, args.sensor_size, args.format)
    _frame_config(ef.sensor_size, args.frame_size)  # the same check as index and query
    rows = event_statistics(
        ef.events, args.windows, sensor_size=ef.sensor_size, frame_size=args.frame_size
    )
    print(event_statistics_markdown(rows))
    if args.out is not None:
        from .evaluation import save_table

        save_table(rows, args.out)
        print(f"-> {args.out}")
    return 0


def _pair_names(args) -> list[tuple[str, str]]:
    if args.pairs:
        if args.reference or args.query:
            raise CliError("give either --pairs or --reference/--query, not both")
        return list(args.pairs)
    if args.dataset == "synthetic":
        return [(args.reference or f"{args.preset}-ref", args.query or f"{args.preset}-query")]
    if not (args.reference and args.query):
        raise CliError(f"--dataset {args.dataset} needs --reference and --query (or --pairs)")
    return [(args.reference, args.query)]


def _loader_options(args, name: str) -> dict:
    if args.dataset == "synthetic":
        return {"duration_s": args.duration}
    if args.dataset == "qcr":
        kw = {"place_percent": args.place_percent}
        if args.annotations:
            kw["annotations"] = args.annotations
        return kw
    kw = {"sync_table": args.sync_table}
    if name in args.sync_start:
        kw["sync_start_s"] = args.sync_start[name]
    return kw


def _traverses(args) -> list[tuple]:
    """The (reference, query) traverse pairs of the options (each traverse loaded once)."""
    from .datasets import load_traverse

    if args.dataset != "synthetic" and not args.root:
        raise CliError(f"--dataset {args.dataset} needs --root")
    if args.dataset != "qcr" and (args.annotations or args.place_percent != "mean-fraction"):
        raise CliError("--annotations and --place-percent are QCR options (--dataset qcr)")
    if args.dataset != "brisbane" and (args.sync_start or args.sync_table != "parquet"):
        raise CliError("--sync-start and --sync-table are Brisbane options (--dataset brisbane)")
    root = args.cache if args.dataset == "synthetic" else args.root
    loaded: dict[str, object] = {}
    pairs = []
    for names in _pair_names(args):
        for name in names:
            if name not in loaded:
                loaded[name] = load_traverse(
                    args.dataset, name, root=root, **_loader_options(args, name)
                )
        pairs.append((loaded[names[0]], loaded[names[1]]))
    return pairs


_DEFAULT_TOLERANCE = {"metres": 0.5, "latlon": 70.0, "percent": 2.0, "frame": 2.0}


#: The TCM figure of eval/demo reaches this far (ms); the lead-in before each run covers it.
_TCM_PLOT_MS = 2.0


#: Columns of the printed table of eval/demo.
_TABLE = (
    "method",
    "window_ms",
    "recall@1",
    "recall@5",
    "recall@10",
    "recall@20",
    "pr_auc",
    "recall@99%precision",
    "tcm_cdf@1ms",
    "n_ref",
    "n_query",
    "seconds",
)


def _merge_runs(parts):
    """One :class:`~flash_jax.evaluation.PairsResult` of several runs on the same pairs.

    Every run evaluated other (method, window) combinations; rows are ordered
    by pair, then window (stably: a window's methods keep their order).
    """
    from dataclasses import fields

    from .evaluation import EvaluationResult, PairsResult, aggregate_pairs

    first = parts[0]
    merged = []
    for per_pair in zip(*(p.results for p in parts), strict=True):
        res = EvaluationResult()
        for part in per_pair:
            for f in fields(res):
                mine, theirs = getattr(res, f.name), getattr(part, f.name)
                mine.extend(theirs) if isinstance(mine, list) else mine.update(theirs)
        res.rows.sort(key=lambda r: float(r["window_us"]))
        merged.append(res)
    order = {label: i for i, label in enumerate(dict.fromkeys(r["pair"] for r in first.rows))}
    rows = sorted(
        (r for p in parts for r in p.rows),
        key=lambda r: (order[r["pair"]], float(r["window_us"])),
    )
    return PairsResult(first.pairs, merged, rows, aggregate_pairs(rows))


def _run_evaluation(
    args, runs, out: Path, *, note: str | None = None, figure_note: str | None = None
) -> int:
    """Evaluate ``runs``, ``[(windows, methods, lead_in_ms, method_options), ...]``, print and
    write one report.

    ``lead_in_ms`` None = the TCM column's 1 ms horizon. ``note`` is printed
    under the table, ``figure_note`` added to the recall figure's title. The TCM and
    precision-recall figures are drawn at the smallest window that every
    method ran at, the similarity figure at the smallest window of all.
    """
    _check_output_folder(out, "--out")  # before minutes of simulation and search
    import numpy as np
    from tqdm import tqdm

    from .evaluation import QuerySubset, evaluate_pairs, save_table
    from .metrics import tcm_cdf_subset, tcm_horizon_windows
    from .plots import plot_pr_curves, plot_recall_vs_window, plot_tcm_cdf
    from .precision_recall import precision_recall

    print(f"loading traverses ({args.dataset}) ...", flush=True)
    pairs = _traverses(args)
    kind = pairs[0][0].positions.kind
    tol = args.tolerance if args.tolerance is not None else _DEFAULT_TOLERANCE[kind]
    margin = args.margin if args.margin is not None else (0.5 if args.dataset == "synthetic" else 0)
    if args.max_queries is not None:
        subset = QuerySubset(step=args.query_step, max_queries=args.max_queries, margin_s=margin)
    else:
        subset = QuerySubset(
            step=args.query_step, blocks=args.blocks, block_size=args.block_size, margin_s=margin
        )
    if args.sequence_length is not None and args.sequence_length < 2:
        raise CliError(f"--sequence-length must be >= 2, got {args.sequence_length}")
    total = sum(len(pairs) * len(windows) * len(methods) for windows, methods, *_ in runs)
    bar = tqdm(total=total, unit="run", desc="evaluating")

    def progress(label):
        bar.set_postfix_str(label)
        bar.update()

    try:
        parts = [
            evaluate_pairs(
                pairs,
                windows=windows,
                methods=methods,
                tolerance=tol,
                query_subset=subset,
                lead_in_ms=lead_in_ms,
                sequence_length=args.sequence_length,
                progress=progress,
                method_options=method_options,
            )
            for windows, methods, lead_in_ms, method_options in runs
        ]
    finally:
        bar.close()
    result = parts[0] if len(parts) == 1 else _merge_runs(parts)
    for (ref, qry), res in zip(pairs, result.results, strict=True):
        print(
            f"\nreference {ref.name}: {len(ref.events):,} events; query {qry.name}: "
            f"{len(qry.events):,} events; tolerance {tol:g} ({kind})"
        )
        _print_table(res.rows, _TABLE)
        chance = {r["window_ms"]: r["chance_recall@1"] for r in res.rows}
        print(
            "chance Recall@1 (a uniformly random reference): "
            + ", ".join(f"{c:.4f} at {w:g} ms" for w, c in chance.items())
        )
        if note:
            print(note)
    out.mkdir(parents=True, exist_ok=True)  # only once there is something to write
    written = ["results.csv", "results.json"]
    save_table(result.rows, out / "results.csv")
    save_table(result.rows, out / "results.json")
    if len(pairs) > 1:
        print(f"\nmean over {len(pairs)} pairs:")
        _print_table(
            result.summary,
            ["method", "window_ms", "n_pairs", "mean_recall@1", "mean_recall@5"]
            + ["mean_pr_auc", "mean_tcm_cdf@1ms", "mean_chance_recall@1"],
        )
        save_table(result.summary, out / "summary.csv")
        save_table(result.summary, out / "summary.json")
        written += ["summary.csv", "summary.json"]
    names = " + ".join(f"{r} vs {q}" for r, q in result.pairs)
    plot_rows = [
        {"method": r["method"], "window_ms": r["window_ms"], "recall@1": r["mean_recall@1"]}
        for r in result.summary
    ]
    title = (
        f"Recall@1 vs window ({names})"
        if len(pairs) == 1
        else f"Recall@1 vs window, mean of {len(pairs)} pairs"
    )
    plot_recall_vs_window(
        plot_rows,
        path=out / "recall_vs_window.png",
        title=title if not figure_note else f"{title}\n{figure_note}",
    )
    first = result.results[0]
    by_window: dict[float, set] = {}
    for r in first.rows:
        by_window.setdefault(float(r["window_us"]), set()).add(r["method"])
    every = set().union(*by_window.values())
    w_sim = min(by_window)
    w0 = min((w for w, m in by_window.items() if m == every), default=w_sim)
    step = next(r["query_step"] for r in first.rows if r["window_us"] == w0)
    taus = np.arange(tcm_horizon_windows(w0 * step, horizon_ms=_TCM_PLOT_MS) + 1)
    curves = {
        m: (taus, tcm_cdf_subset(c, pos, taus, scored=sc))
        for (m, w), (c, pos, sc) in first.sequences.items()
        if w == w0
    }
    plot_tcm_cdf(
        curves,
        window_us=w0 * step,
        max_ms=_TCM_PLOT_MS,
        path=out / "tcm_cdf.png",
        title=f"TCM CDF at {w0 / 1000:g} ms windows ({result.pairs[0][0]} vs {result.pairs[0][1]})",
    )
    written += ["recall_vs_window.png", "tcm_cdf.png"]
    pr = {
        m: precision_recall(first.correct[(m, w)], c)
        for (m, w), c in first.confidence.items()
        if w == w0
    }
    plot_pr_curves(
        pr,
        path=out / "pr_curves.png",
        title=f"Precision-recall at {w0 / 1000:g} ms "
        f"({result.pairs[0][0]} vs {result.pairs[0][1]})",
    )
    _similarity_figure(pairs[0], first, w_sim, tol, out / "similarity.png")
    written += ["pr_curves.png", "similarity.png"]
    print(f"wrote {', '.join(written)} to {out}/")
    return 0


#: The similarity figure shows at most this many references (every k-th) and queries.
_SIMILARITY_REFS, _SIMILARITY_QUERIES = 1500, 300


def _similarity_figure(pair, result, window_us: float, tol: float, path: Path) -> None:
    """Flash (RAC) scores of the evaluated queries against every k-th reference.

    Marks each query's answer (Flash's best match over the whole database
    when ``flash`` was evaluated at this window, else the brightest drawn
    column) and its true match (the drawn reference closest in position).
    """
    import numpy as np

    from .frames import packed_frames
    from .ground_truth import distance, match_is_correct
    from .plots import plot_similarity_matrix
    from .search import flash_scores
    from .windows import window_grid

    ref, qry = pair
    n_ref = window_grid(ref.events["t"], window_us).n_windows
    step = max(1, -(-n_ref // _SIMILARITY_REFS))
    cols = np.arange(0, n_ref, step)
    rows = result.query_windows[window_us][:_SIMILARITY_QUERIES]
    common = dict(sensor_size=ref.sensor_size)
    r_f, r_t = packed_frames(ref.events, window_us, windows=cols, **common)
    q_f, q_t = packed_frames(qry.events, window_us, windows=rows, **common)
    scores = np.asarray(flash_scores(q_f, r_f))
    q_pos, r_pos = qry.positions.at(q_t), ref.positions.at(r_t)
    kind = ref.positions.kind
    every = np.broadcast_to(np.arange(len(cols)), scores.shape)
    gt = match_is_correct(q_pos, r_pos, every, tolerance=tol, kind=kind)
    n_q = len(rows)
    d = distance(
        np.repeat(q_pos, len(cols), axis=0),
        np.tile(r_pos, (n_q,) + (1,) * (r_pos.ndim - 1)),
        kind=kind,
    )
    closest = cols[np.argmin(d.reshape(n_q, len(cols)), axis=1)]
    searched = result.matches.get(("flash", float(window_us)))
    if searched is not None:
        best = np.asarray(searched).reshape(len(result.query_windows[window_us]), -1)[:n_q, 0]
        label = "Flash's best match"
    else:
        best, label = cols[np.argmax(scores, axis=1)], "brightest drawn reference"
    plot_similarity_matrix(
        scores,
        true_match=gt,
        ref_index=cols,
        best_match=best,
        closest_ref=closest,
        best_label=label,
        path=path,
        title=f"Flash S_w (RAC), {window_us / 1000:g} ms windows, tolerance {tol:g} ({kind})\n"
        f"{n_q} queries x {len(cols):,} references (step {step} of {n_ref:,})",
    )


def cmd_demo(args) -> int:
    args.dataset, args.reference, args.query, args.pairs = "synthetic", None, None, []
    args.annotations, args.place_percent, args.sync_start, args.sync_table = (
        None,
        "mean-fraction",
        {},
        "parquet",
    )
    windows = list(DEMO_WINDOWS[:2] if args.quick else DEMO_WINDOWS)
    from .methods import METHODS

    methods = ["flash", "flash-norac", "zoom", "sad"] if args.quick else list(METHODS)
    subms = list(DEMO_SUBMS_METHODS)
    # sub-ms frames are sparse: the transposed layout (identical results) is far cheaper there
    transposed = {name: {"layout": "transposed"} for name in subms}
    runs = [
        (list(DEMO_SUBMS_WINDOWS), subms, None, transposed),
        (windows, methods, _TCM_PLOT_MS, None),
    ]
    note = f"sub-ms windows: {', '.join(subms)} only; the count baselines start at 1 ms"
    short = "sub-ms: Flash only; the count baselines from 1 ms"
    return _run_evaluation(args, runs, Path(args.out), note=note, figure_note=short)


def cmd_eval(args) -> int:
    return _run_evaluation(args, [(args.windows, args.methods, _TCM_PLOT_MS, None)], Path(args.out))


def cmd_bench(args) -> int:
    from .bench.cli import build_parser as bench_parser
    from .bench.cli import main as bench_main

    known, _ = bench_parser().parse_known_args(args.bench_args)
    _check_output_folder(known.out, "--out")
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
            "--duration",
            type=float,
            default=None,
            help="synthetic traverse length in seconds (default 60: chance Recall@1 < 2 %%)",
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
            "--sequence-length",
            type=int,
            default=None,
            help="also report every method after sequence matching of this length "
            "(rows '<method>+seq<L>'; velocity ratios 0.5-1.5; see flash_jax.sequence)",
        )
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
    p.add_argument("--quick", action="store_true", help="2 windows and 4 methods")
    eval_options(p)
    # fewer queries than eval's default 10 x 32: the 60 s pair's databases are large
    p.set_defaults(blocks=5, block_size=20)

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
    p.add_argument(
        "--processes",
        type=int,
        default=None,
        metavar="N",
        help="split the database over N local processes (a distributed run on this machine; "
        "on several hosts run the command on each with JAX_COORDINATOR_ADDRESS, "
        "JAX_NUM_PROCESSES and JAX_PROCESS_ID set); the same matches",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="join a distributed run from the environment (JAX_* variables, or SLURM / Open "
        "MPI as jax.distributed detects them); implied when JAX_COORDINATOR_ADDRESS is set",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        metavar="SECONDS",
        help="distributed runs: seconds to wait for the coordinator, and to notice a dead "
        "process (default 60)",
    )
    event_options(p)

    p = add(
        "localize",
        "Localise an event stream online, window by window, as it arrives.",
        "flash-vpr localize db.h5 query.aedat4 --window 0.125ms --speed max --out estimates.csv",
        cmd_localize,
    )
    p.add_argument("database", help="database file from 'flash-vpr index'")
    p.add_argument("events", help="query event file, replayed as a stream")
    p.add_argument(
        "--window", type=_window, default=None, help="window duration (default: the database's)"
    )
    p.add_argument(
        "--speed",
        type=_speed,
        default=1.0,
        help="replay pace: 1 = recorded speed (default), 2 = twice as fast, max = no waiting",
    )
    p.add_argument("--packet", type=_window, default="1ms", help="packet duration (default 1ms)")
    p.add_argument("--out", default="estimates.csv", help="CSV of estimates (written atomically)")
    p.add_argument("--no-rac", action="store_true", help="disable Reference Activity Compensation")
    p.add_argument(
        "--layout",
        choices=("dense", "transposed", "auto"),
        default="auto",
        help="search layout (default auto; all give the same matches)",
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
        "--pairs",
        type=_pairs,
        default=[],
        help="several pairs instead: REF:QUERY,REF:QUERY,... (per-pair table and mean)",
    )
    p.add_argument(
        "--annotations",
        default=None,
        help="QCR: your own place-annotation table (CSV; format: flash_jax.datasets.qcr)",
    )
    p.add_argument(
        "--place-percent",
        default="mean-fraction",
        choices=["mean-fraction", "time-fraction", "table"],
        help="QCR: route percent of the places (default mean-fraction: time fractions "
        "averaged over the annotated traverses; see flash_jax.datasets.qcr)",
    )
    p.add_argument(
        "--sync-table",
        default="parquet",
        help="Brisbane: the published start-time table (flash_jax.datasets.brisbane."
        "SYNC_START_S; default parquet)",
    )
    p.add_argument(
        "--sync-start",
        type=_sync_start,
        default={},
        help="Brisbane: override start times, NAME=UNIX_SECONDS[,NAME=...] "
        "(e.g. sunset1=1587452582.35)",
    )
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


#: Errors reported as one line (exit 1): bad input, files, numbers, memory, imports.
USER_ERRORS = (CliError, ValueError, TypeError, ArithmeticError, MemoryError, OSError, ImportError)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    if isinstance(err, MemoryError) and not isinstance(err, ValueError):
        return f"out of memory: {text}" if text else "out of memory"
    return text or type(err).__name__


def run_command(func, args) -> int:
    """Run one command under the shared error and signal handling (every command).

    * SIGINT / SIGTERM: exit 130 / 143 with ``flash-vpr: interrupted``; the
      signal is recorded, so one that Python swallowed in a callback still
      stops the command at its next safe point (at the latest before an
      output file is replaced) and still gives the exit code; one the
      import of flash_jax held before the guard existed stops it before any work;
    * :data:`USER_ERRORS`: one line ``flash-vpr: error: ...``, exit 1;
    * anything else: one line naming the exception type and ``--debug``, exit 1;
    * ``args.debug``: re-raise instead (the traceback).
    """
    from .atomic import Interrupted, check_interrupted, interrupt_guard, interrupted_signal

    def interrupted(signum) -> int:
        print("flash-vpr: interrupted", file=sys.stderr)
        return 128 + signum

    with interrupt_guard():
        try:
            check_interrupted()  # a signal held while flash_jax was imported
            rc = int(func(args) or 0)
        except KeyboardInterrupt as err:
            signum = err.signum if isinstance(err, Interrupted) else interrupted_signal()
            return interrupted(signum or 2)
        except Exception as err:
            if interrupted_signal() is not None:  # the interrupt surfaced as another error
                return interrupted(interrupted_signal())
            if args.debug:
                raise
            if isinstance(err, USER_ERRORS):
                print(f"flash-vpr: error: {_one_line(err)}", file=sys.stderr)
            else:
                print(
                    f"flash-vpr: error: internal error ({type(err).__name__}: {_one_line(err)}); "
                    "rerun with --debug for the traceback",
                    file=sys.stderr,
                )
            return 1
        if interrupted_signal() is not None:  # swallowed, and nothing was committed after it
            return interrupted(interrupted_signal())
        return rc


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    rest = [a for a in argv if a != "--debug"]
    if rest[:1] == ["bench"] and any(h in rest[1:] for h in ("-h", "--help")):
        # the benchmark has its own options: show them, not the wrapper's
        from .bench.cli import main as bench_main

        return bench_main(rest[1:])
    if rest[:1] == ["bench"]:
        # argparse's REMAINDER drops options that come first (bench --quick): hand them over whole
        i = argv.index("bench")
        args = parser.parse_args(argv[: i + 1])
        args.bench_args = [a for a in argv[i + 1 :] if a != "--debug"]
        args.debug = args.debug or "--debug" in argv[i + 1 :]
    else:
        args = parser.parse_args(argv)
    return run_command(args.func, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
