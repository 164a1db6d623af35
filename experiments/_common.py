"""Shared plumbing of the experiment scripts: options, traverses, output folders, tables.

Every script reproduces one result of the paper on a reference/query traverse
pair: the bundled simulator by default (``--dataset synthetic``, no
download), or the real data with ``--dataset brisbane|qcr --root PATH
--reference NAME --query NAME``. Outputs go to ``results/<script name>/``
(``--out`` overrides), tables as CSV + JSON (:func:`flash_jax.save_table`,
atomic) and figures as PNG (:mod:`flash_jax.plots`, atomic).
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import flash_jax as fj
from flash_jax.atomic import atomic_path

RESULTS = Path(__file__).resolve().parent.parent / "results"

#: Ground-truth tolerance per position kind: metres (metres, latlon), percentage points
#: (percent), frames (frame); the synthetic traverses use metres.
DEFAULT_TOLERANCE = {"metres": 0.5, "latlon": 70.0, "percent": 2.0, "frame": 2.0}

#: Synthetic traverse length of the experiments (s): a 5 m route keeps the 0.125 ms and
#: 15.6 us databases small on 2 cores; chance Recall@1 is then ~0.2 (the rows say it).
SHORT_DURATION_S = 5.0

#: Methods that are the paper's baselines (the "best baseline" of its ratios).
BASELINES = ("sad", "randpix-sad", "sparse-event-vpr", "sparse-event-vpr-mean-sampling")


def windows_arg(text: str) -> list[str]:
    """``"0.125ms,1ms"`` -> ``["0.125ms", "1ms"]`` (validated)."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError("give at least one window, e.g. 0.125ms,1ms")
    for item in items:
        try:
            fj.as_window_us(item)
        except (TypeError, ValueError) as err:
            raise argparse.ArgumentTypeError(str(err)) from None
    return items


def methods_arg(text: str) -> list[str]:
    """``"flash,sad"`` or ``"all"`` -> method names of :data:`flash_jax.METHODS`."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if items == ["all"]:
        return list(fj.METHODS)
    unknown = [m for m in items if m not in fj.METHODS]
    if unknown or not items:
        raise argparse.ArgumentTypeError(f"unknown method(s) {unknown}; one of {list(fj.METHODS)}")
    return items


def parser(description: str, *, pair: bool = True) -> argparse.ArgumentParser:
    """An argument parser with the dataset, output and query-subset options."""
    p = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    d = p.add_argument_group("data")
    d.add_argument("--dataset", default="synthetic", choices=["synthetic", "brisbane", "qcr"])
    d.add_argument("--root", default=None, help="dataset folder (brisbane, qcr)")
    d.add_argument("--reference", default=None, help="reference traverse name")
    if pair:
        d.add_argument("--query", default=None, help="query traverse name")
    d.add_argument(
        "--preset",
        default="indoor",
        choices=["indoor", "outdoor"],
        help="synthetic preset: indoor (QCR-like, default) or outdoor (Brisbane-like)",
    )
    d.add_argument(
        "--duration",
        type=float,
        default=SHORT_DURATION_S,
        help=f"synthetic traverse seconds (default {SHORT_DURATION_S:g}: short, so the sub-ms "
        "databases stay small; the library's default pair is 60 s, see chance_recall@1)",
    )
    d.add_argument("--seed", type=int, default=0, help="synthetic traverse seed")
    d.add_argument(
        "--cache",
        default=str(Path.home() / ".cache" / "flash_jax"),
        help="cache folder of simulated traverses ('' for none)",
    )
    if pair:
        d.add_argument(
            "--tolerance",
            type=float,
            default=None,
            help="ground-truth tolerance (default 0.5 m synthetic, 70 m Brisbane, 2 %% QCR)",
        )
    p.add_argument("--out", default=None, help="output folder (default results/<script>/)")
    return p


def add_subset_options(p: argparse.ArgumentParser, *, blocks=None, block_size=32, max_queries=300):
    """Query-subset options (:class:`flash_jax.QuerySubset`)."""
    g = p.add_argument_group("query subset")
    g.add_argument(
        "--max-queries",
        type=int,
        default=None if blocks else max_queries,
        help="at most this many evenly spaced query windows",
    )
    g.add_argument(
        "--blocks",
        type=int,
        default=blocks,
        help="instead: this many runs of consecutive query windows (needed for TCM)",
    )
    g.add_argument("--block-size", type=int, default=block_size, help="windows per run")
    g.add_argument("--query-step", type=int, default=1, help="use every k-th query window")
    g.add_argument(
        "--margin",
        type=float,
        default=None,
        help="seconds of the query traverse left out at each end (default 0.5 on synthetic, "
        "whose 5 m route makes the first 0.5 m = tolerance a free hit for the tie rule's "
        "answer 'reference 0'; 0 on real data)",
    )


def query_subset(args, query: fj.Traverse) -> fj.QuerySubset:
    """The :class:`flash_jax.QuerySubset` of the parsed options for this query traverse."""
    margin = args.margin if args.margin is not None else (0.5 if args.dataset == "synthetic" else 0)
    kw = dict(step=args.query_step, margin_s=margin)
    if args.blocks is not None:
        return fj.QuerySubset(blocks=args.blocks, block_size=args.block_size, **kw)
    return fj.QuerySubset(max_queries=args.max_queries, **kw)


def _synthetic_kw(args) -> dict:
    return {"duration_s": args.duration, "seed": args.seed}


def load_one(args, name: str | None, role: str) -> fj.Traverse:
    """One traverse of ``args.dataset`` (synthetic default: ``<preset>-<role>``)."""
    if args.dataset == "synthetic":
        return fj.load_traverse(
            "synthetic",
            name or f"{args.preset}-{role}",
            root=args.cache or None,
            **_synthetic_kw(args),
        )
    if not (args.root and name):
        raise SystemExit(f"--dataset {args.dataset} needs --root and --reference/--query")
    return fj.load_traverse(args.dataset, name, root=args.root)


def load_pair(args) -> tuple[fj.Traverse, fj.Traverse]:
    """The reference and query traverses of the parsed options."""
    if args.dataset != "synthetic" and not (args.root and args.reference and args.query):
        raise SystemExit(f"--dataset {args.dataset} needs --root, --reference and --query")
    print(f"loading traverses ({args.dataset}) ...", flush=True)
    return load_one(args, args.reference, "ref"), load_one(args, args.query, "query")


def evaluate(args, ref: fj.Traverse, qry: fj.Traverse, *, windows, label: str, **options):
    """:func:`flash_jax.evaluate` with the parsed tolerance and query subset, behind a bar.

    Returns:
      ``(result, tolerance)``.
    """
    tol = tolerance(args, ref)
    with progress_bar(len(windows) * len(args.methods), label) as step:
        result = fj.evaluate(
            ref,
            qry,
            windows=windows,
            methods=args.methods,
            tolerance=tol,
            query_subset=query_subset(args, qry),
            progress=step,
            **options,
        )
    return result, tol


def tolerance(args, ref: fj.Traverse) -> float:
    """``--tolerance`` or the default of the positions' kind."""
    return args.tolerance if args.tolerance is not None else DEFAULT_TOLERANCE[ref.positions.kind]


def out_dir(args, script: str) -> Path:
    """The output folder (created): ``--out`` or ``results/<script>/``."""
    path = Path(args.out) if args.out else RESULTS / script
    path.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def progress_bar(total: int, desc: str) -> Iterator:
    """A tqdm bar; yields the ``progress=`` callback of the library functions."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="run")

    def step(label: str = "") -> None:
        bar.set_postfix_str(label)
        bar.update()

    try:
        yield step
    finally:
        bar.close()


def write_table(rows: Sequence[dict], folder: Path, stem: str) -> list[Path]:
    """``<stem>.csv`` and ``<stem>.json`` in ``folder`` (atomic)."""
    return [
        fj.save_table(rows, folder / f"{stem}.csv"),
        fj.save_table(rows, folder / f"{stem}.json"),
    ]


def write_results(folder: Path, stem: str, record: dict, text: str) -> tuple[Path, Path]:
    """``<stem>.json`` (``record``) and ``<stem>.md`` (``text``) in ``folder``, atomically."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = folder / f"{stem}.json", folder / f"{stem}.md"
    with atomic_path(paths[0]) as tmp:
        tmp.write_text(json.dumps(record, indent=2) + "\n")
    with atomic_path(paths[1]) as tmp:
        tmp.write_text(text)
    return paths


def fmt(value) -> str:
    if isinstance(value, float):
        return "nan" if value != value else f"{value:.4g}"
    return str(value)


def print_table(rows: Sequence[dict], columns: Sequence[str]) -> None:
    """A plain aligned text table of ``columns``."""
    widths = [max(len(c), *(len(fmt(r.get(c, ""))) for r in rows)) for c in columns]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)))
    for r in rows:
        print("  ".join(fmt(r.get(c, "")).ljust(w) for c, w in zip(columns, widths, strict=True)))


def report(paths: Sequence[Path]) -> None:
    """Print where the outputs went."""
    folder = Path(paths[0]).parent
    print(f"wrote {', '.join(Path(p).name for p in paths)} to {folder}/")


def describe_pair(ref: fj.Traverse, qry: fj.Traverse, tol: float) -> dict:
    """Facts about the traverses, kept in the JSON metadata."""
    return {
        "reference": ref.name,
        "query": qry.name,
        "reference_events": int(len(ref.events)),
        "query_events": int(len(qry.events)),
        "tolerance": tol,
        "position_kind": ref.positions.kind,
    }


def ratio(a: float, b: float) -> float:
    """``a / b`` (NaN when ``b`` is 0 and ``a`` too, inf when only ``b`` is)."""
    if b == 0:
        return float("nan") if a == 0 else float("inf")
    return a / b
