"""TCM CDF at 0.125 ms windows for every method (the paper's Fig. "Time between Correct Match").

The time between correct matches (TCM, method.md section 5) needs queries
that are consecutive windows, so the queries are runs of consecutive windows
(:class:`flash_jax.QuerySubset` with ``blocks``), evenly spread over the
traverse; each run starts its own TCM count and the distribution is pooled
over runs, normalised by all evaluated queries. The headline number is the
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
from flash_jax.metrics import tcm_horizon_windows, tcm_values
from flash_jax.plots import plot_tcm_cdf

NAME = "tcm_cdf"
#: Extra horizons (ms) reported besides the headline 1 ms.
HORIZONS_MS = (0.5, 2.0, 5.0)


def runs_of(n_query: int, block_size: int) -> list[tuple[int, int]]:
    """The runs of :meth:`flash_jax.QuerySubset.select` with ``blocks``: equal, back to back."""
    size = min(block_size, n_query)
    return [(b, b + size) for b in range(0, n_query - size + 1, size)]


def pooled_sequence(correct, runs) -> np.ndarray:
    """One correctness sequence with exactly the pooled TCM values of the runs.

    The pooled TCM values ``v`` (each run counted from its first window) are
    placed back to back (correct at ``cumsum(v) - 1``) and padded with misses
    to the same number of queries ``N``, so :func:`flash_jax.tcm_cdf` of it
    is the pooled CDF, normalised by all queries (misses after the last
    correct query only enter through ``N``).
    """
    correct = np.asarray(correct, dtype=bool)
    values = [tcm_values(correct[b:e]) for b, e in runs if e > b]
    values = np.concatenate(values) if values else np.zeros(0, np.int64)
    seq = np.zeros(len(correct), dtype=bool)
    seq[np.cumsum(values) - 1] = True
    return seq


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
    result, tol = common.evaluate(
        args, ref, qry, windows=[args.window], label="TCM", top_n=1, horizon_ms=args.horizon_ms
    )
    w_us = result.rows[0]["window_us"] * result.rows[0]["query_step"]
    sequences, rows = {}, []
    for r in result.rows:
        correct = result.correct[(r["method"], r["window_us"])]
        runs = runs_of(len(correct), subset.block_size) if subset.blocks else [(0, len(correct))]
        seq = pooled_sequence(correct, runs)
        sequences[r["method"]] = seq
        row = {
            "method": r["method"],
            "window_ms": r["window_ms"],
            "recall@1": r["recall@1"],
            f"tcm_cdf@{args.horizon_ms:g}ms": r["tcm_cdf@1ms"],
        }
        for h in HORIZONS_MS:
            tau = tcm_horizon_windows(w_us, horizon_ms=h)
            row[f"tcm_cdf@{h:g}ms"] = float(fj.tcm_cdf(seq, [tau])[1][0])
        row.update(
            n_query=r["n_query"], n_runs=len(runs), query_subset=r["query_subset"], n_ref=r["n_ref"]
        )
        rows.append(row)
    key = f"tcm_cdf@{args.horizon_ms:g}ms"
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
        sequences,
        window_us=w_us,
        horizon_ms=args.horizon_ms,
        path=png,
        title=f"TCM CDF, {float(fj.as_window_us(args.window)) / 1000:g} ms windows "
        f"({len(runs)} runs of consecutive queries, pooled)",
    )
    paths.append(png)
    common.report(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
