"""TCM CDF at 0.125 ms windows for every method (the paper's Fig. "Time between Correct Match").

The time between correct matches (TCM: the time from one correct top-1 match to
the next) needs queries that are consecutive windows, so the queries are runs of consecutive windows
(:class:`flash_jax.QuerySubset` with ``blocks``), evenly spread over the
traverse, each preceded by unscored lead-in windows covering the largest
horizon (5 ms = 40 windows at 0.125 ms), so the first queries of a run are
timed from the previous correct match, wherever it lies: the CDF is the
whole-traverse CDF over the scored queries
(:func:`flash_jax.metrics.tcm_cdf_subset`), not a per-run restart (which
inflates low-recall methods ~3x). The headline number is the
CDF at 1 ms (8 windows of 0.125 ms) and its ratio to the best baseline's
(the paper: Flash 13.91x on QCR, 10.46x on Brisbane, best baseline SAD).

    python experiments/tcm_cdf.py
    python experiments/tcm_cdf.py --dataset brisbane --root ~/data/brisbane \
        --reference sunset1 --query sunset2 --blocks 50 --block-size 80

Writes ``tcm_cdf.{csv,json,png}``.
"""

from __future__ import annotations

import _common as common  # experiments/ is on sys.path when run as a script
import numpy as np

import flash_jax as fj
from flash_jax.evaluation import tcm_column
from flash_jax.metrics import tcm_cdf_subset, tcm_horizon_windows
from flash_jax.plots import plot_tcm_cdf

NAME = "tcm_cdf"
#: Extra horizons (ms) reported besides the headline 1 ms.
HORIZONS_MS = (0.5, 2.0, 5.0)


def main(argv=None) -> int:
    p = common.parser(__doc__.splitlines()[0])
    p.add_argument("--window", default="0.125ms", help="window size (default 0.125ms)")
    p.add_argument("--methods", type=common.methods_arg, default=list(fj.METHODS))
    p.add_argument("--horizon-ms", type=float, default=1.0, help="headline horizon (1 ms)")
    common.add_subset_options(p, blocks=10, block_size=40)
    args = p.parse_args(argv)
    common.windows_arg(args.window)
    out = common.out_dir(args, NAME)
    ref, qry = common.load_pair(args)
    subset = common.query_subset(args, qry)
    lead_in_ms = max(args.horizon_ms, *HORIZONS_MS)
    result, tol = common.evaluate(
        args,
        ref,
        qry,
        windows=[args.window],
        label="TCM",
        top_n=1,
        horizon_ms=args.horizon_ms,
        lead_in_ms=lead_in_ms,
    )
    w_us = result.rows[0]["window_us"] * result.rows[0]["query_step"]
    taus = np.arange(tcm_horizon_windows(w_us, horizon_ms=lead_in_ms) + 1)
    n_runs = len(subset.select(fj.window_grid(qry.events["t"], args.window).starts_us())[2])
    curves, rows = {}, []
    for r in result.rows:
        correct, positions, scored = result.sequences[(r["method"], r["window_us"])]
        cdf = tcm_cdf_subset(correct, positions, taus, scored=scored)
        curves[r["method"]] = (taus, cdf)
        row = {
            "method": r["method"],
            "window_ms": r["window_ms"],
            "recall@1": r["recall@1"],
            tcm_column(args.horizon_ms): r[tcm_column(args.horizon_ms)],
        }
        for h in HORIZONS_MS:
            row[tcm_column(h)] = float(cdf[tcm_horizon_windows(w_us, horizon_ms=h)])
        row.update(
            n_query=r["n_query"],
            n_lead_in=r["n_lead_in"],
            n_runs=n_runs,
            query_subset=r["query_subset"],
            n_ref=r["n_ref"],
        )
        rows.append(row)
    key = tcm_column(args.horizon_ms)
    baselines = [r for r in rows if r["method"] in common.BASELINES]
    best = max(baselines, key=lambda r: r[key]) if baselines else None
    for r in rows:
        r["best_baseline"] = best["method"] if best else ""
        r["ratio_vs_best_baseline"] = common.ratio(r[key], best[key]) if best else float("nan")
    print(f"{ref.name} vs {qry.name}, tolerance {tol:g} ({ref.positions.kind})")
    common.print_table(rows, ["method", "recall@1", key, "ratio_vs_best_baseline", "n_query"])
    paths = common.write_table(rows, out, NAME)
    png = out / f"{NAME}.png"
    plot_tcm_cdf(
        curves,
        window_us=w_us,
        horizon_ms=args.horizon_ms,
        max_ms=lead_in_ms,
        path=png,
        title=f"TCM CDF, {float(fj.as_window_us(args.window)) / 1000:g} ms windows "
        f"({n_runs} runs of consecutive queries with lead-in)",
    )
    paths.append(png)
    common.report(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
