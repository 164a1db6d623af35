"""Database subsampling 1x..2048x with Flash (the paper's figure on sub-sampling the database).

Keeps every ``factor``-th reference frame (factor 1, 2, 4, ..., 2048) and
reports Recall@1 at each (:func:`flash_jax.subsampling_study`), the database
storage (bytes of the kept frames) and the search time (one call matching
all queries, timed after a warm-up call of the same shape so that XLA
compilation is excluded), each also relative to the full database (the
paper: "cutting storage and search time by 50 %" per halving).

"Recall@1 lost" is relative, in two forms (both in the table):

* ``relative_drop_vs_full`` = ``1 - R(f) / R(1)``: lost against the full
  database (the paper's "2048x costs 61.4 %");
* ``relative_drop`` = ``1 - R(f) / R(f_prev)``: lost by this halving, against
  the previous factor of the list (the paper's "the first halving costs
  36.8 %"); ``summary`` gives the first halving's, the mean per halving and
  the total at the largest factor.

The paper at 0.125 ms: first halving -36.8 % QCR / -3.6 % Brisbane, mean per
halving 11.6 % / 4.8 %, 2048x -61.4 % / -23.5 %.

    python experiments/subsampling.py
    python experiments/subsampling.py --methods flash,zoom
    python experiments/subsampling.py --dataset brisbane --root ~/data/brisbane \
        --reference sunset1 --query sunset2

Writes ``subsampling.{csv,json,png}`` and ``summary.{csv,json}``.
"""

from __future__ import annotations

import time

import _common as common  # experiments/ is on sys.path when run as a script
import numpy as np

import flash_jax as fj
from flash_jax.evaluation import safe_count_frames
from flash_jax.metrics import SUBSAMPLING_FACTORS
from flash_jax.plots import plot_recall_vs_subsampling

NAME = "subsampling"


def build(traverse, window, kind):
    """Frames (packed binary or counts) and their window starts."""
    if kind == "binary":
        return fj.packed_frames(traverse.events, window, sensor_size=traverse.sensor_size)
    return safe_count_frames(
        traverse.events, window, sensor_size=traverse.sensor_size, frame_size=fj.DEFAULT_FRAME_SIZE
    )


def summarise(rows: list[dict]) -> dict:
    """First-halving drop, mean drop per halving, total drop at the largest factor."""
    drops = [r["relative_drop"] for r in rows[1:]]
    return {
        "method": rows[0].get("method", ""),
        "recall@1_full": rows[0]["recall@1"],
        "first_halving_drop": drops[0] if drops else float("nan"),
        "mean_drop_per_halving": float(np.nanmean(drops)) if drops else float("nan"),
        "largest_factor": rows[-1]["factor"],
        "total_drop": rows[-1]["relative_drop_vs_full"],
    }


def main(argv=None) -> int:
    p = common.parser(__doc__.splitlines()[0])
    p.add_argument("--window", default="0.125ms", help="window size (default 0.125ms)")
    p.add_argument("--methods", type=common.methods_arg, default=["flash"])
    p.add_argument(
        "--factors",
        default=",".join(map(str, SUBSAMPLING_FACTORS)),
        help="comma-separated subsampling factors (default 1,2,...,2048)",
    )
    common.add_subset_options(p)
    args = p.parse_args(argv)
    common.windows_arg(args.window)
    factors = [int(f) for f in args.factors.split(",") if f.strip()]
    out = common.out_dir(args, NAME)
    ref, qry = common.load_pair(args)
    tol = common.tolerance(args, ref)
    kind = ref.positions.kind
    subset = common.query_subset(args, qry)
    rows, summary = [], []
    frames = {}
    with common.progress_bar(len(factors) * len(args.methods), "subsampling") as step:
        for name in args.methods:
            method = fj.get_method(name)
            if method.frames not in frames:
                ref_f, ref_t = build(ref, args.window, method.frames)
                q_f, q_t = build(qry, args.window, method.frames)
                sel, _, _ = subset.select(q_t)
                frames[method.frames] = (np.asarray(ref_f), ref_t, np.asarray(q_f)[sel], q_t[sel])
            ref_f, ref_t, q_f, q_t = frames[method.frames]
            usable = [f for f in factors if f <= len(ref_f)]
            cost = {}

            def match_fn(idx, method=method, ref_f=ref_f, q_f=q_f, name=name, cost=cost):
                kept = ref_f[idx]
                db = method.prepare(kept)
                np.asarray(method.match(db, q_f)[0])  # warm-up: compiles this shape
                t0 = time.perf_counter()
                matched = np.asarray(method.match(db, q_f)[0])
                cost[len(idx)] = (int(kept.nbytes), time.perf_counter() - t0)
                step(f"{name}, {len(idx)} refs")
                return matched

            study = fj.subsampling_study(
                match_fn,
                qry.positions.at(q_t),
                ref.positions.at(ref_t),
                tolerance=tol,
                kind=kind,
                factors=usable,
            )
            full_bytes, full_s = cost[study[0]["n_ref"]]
            study = [
                dict(
                    r,
                    method=name,
                    window_ms=float(fj.as_window_us(args.window)) / 1000,
                    n_query=len(q_f),
                    storage_bytes=cost[r["n_ref"]][0],
                    storage_vs_full=cost[r["n_ref"]][0] / full_bytes,
                    search_s=cost[r["n_ref"]][1],
                    search_vs_full=cost[r["n_ref"]][1] / full_s,
                )
                for r in study
            ]
            rows += study
            summary.append(summarise(study))
    print(f"{ref.name} vs {qry.name}, tolerance {tol:g} ({kind}), window {args.window}")
    common.print_table(
        rows,
        ["method", "factor", "n_ref", "recall@1", "relative_drop", "relative_drop_vs_full"]
        + ["storage_bytes", "storage_vs_full", "search_s", "search_vs_full"],
    )
    print()
    common.print_table(
        summary,
        ["method", "recall@1_full", "first_halving_drop", "mean_drop_per_halving", "total_drop"],
    )
    paths = common.write_table(rows, out, NAME) + common.write_table(summary, out, "summary")
    png = out / f"{NAME}.png"
    plot_recall_vs_subsampling(
        rows, path=png, title=f"Database subsampling, {args.window} ({ref.name} vs {qry.name})"
    )
    paths.append(png)
    common.report(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
