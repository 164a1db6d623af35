"""Recall@1 vs event window size for every method (the paper's Fig. "Recall@1 across window sizes").

Evaluates Flash, Flash-noRAC, Zoom, Zoom-noRAC and the baselines (SAD,
Rand-Pix+SAD, Sparse-Event-VPR in both pixel-selection variants) at each
window size on a reference/query pair, and reports, besides the tidy table,
the paper's summary ratios: each method's mean Recall@1 over all windows and
over the sub-millisecond windows divided by the best baseline's.

    python experiments/recall_vs_window.py                      # synthetic, ~4 windows
    python experiments/recall_vs_window.py --paper              # sub-ms .. 1 s
    python experiments/recall_vs_window.py --dataset brisbane --root ~/data/brisbane \
        --reference sunset1 --query sunset2 --paper

Writes ``recall_vs_window.{csv,json,png}`` and ``summary.{csv,json}``.
"""

from __future__ import annotations

import _common as common  # experiments/ is on sys.path when run as a script
import numpy as np

import flash_jax as fj
from flash_jax.plots import plot_pr_curves, plot_recall_vs_window
from flash_jax.precision_recall import precision_recall

NAME = "recall_vs_window"
DEFAULT_WINDOWS = ("0.125ms", "0.5ms", "2ms", "10ms")
#: Sub-ms up to 1 s. The paper's figure spans this range; its exact list is not in the text.
PAPER_WINDOWS = (
    "0.125ms",
    "0.25ms",
    "0.5ms",
    "0.75ms",
    "1ms",
    "5ms",
    "10ms",
    "50ms",
    "100ms",
    "500ms",
    "1000ms",
)


def summarise(rows: list[dict]) -> list[dict]:
    """Mean Recall@1 per method over all / sub-ms windows, and the ratio to the best baseline."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    out = []
    for scope, keep in (("all windows", lambda w: True), ("sub-ms windows", lambda w: w < 1.0)):
        sel = [r for r in rows if keep(r["window_ms"])]
        if not sel:
            continue
        mean = {
            m: float(np.mean([r["recall@1"] for r in sel if r["method"] == m])) for m in methods
        }
        baselines = [m for m in methods if m in common.BASELINES]
        best = max(baselines, key=lambda m: mean[m]) if baselines else None
        for m in methods:
            out.append(
                {
                    "scope": scope,
                    "method": m,
                    "n_windows": len({r["window_ms"] for r in sel}),
                    "mean_recall@1": mean[m],
                    "best_baseline": best or "",
                    "ratio_vs_best_baseline": common.ratio(mean[m], mean[best])
                    if best
                    else float("nan"),
                }
            )
    return out


def main(argv=None) -> int:
    p = common.parser(__doc__.splitlines()[0])
    p.add_argument("--windows", type=common.windows_arg, default=None, help="e.g. 0.125ms,1ms")
    p.add_argument("--paper", action="store_true", help="the paper's range, 0.125 ms .. 1 s")
    p.add_argument("--methods", type=common.methods_arg, default=list(fj.METHODS))
    p.add_argument("--top-n", type=int, default=20, help="matches kept per query (recall@20)")
    common.add_subset_options(p)
    args = p.parse_args(argv)
    windows = args.windows or list(PAPER_WINDOWS if args.paper else DEFAULT_WINDOWS)
    out = common.out_dir(args, NAME)
    ref, qry = common.load_pair(args)
    result, tol = common.evaluate(
        args, ref, qry, windows=windows, label="recall vs window", top_n=args.top_n
    )
    rows = [dict(r, reference=ref.name, query=qry.name) for r in result.rows]
    summary = summarise(rows)
    print(f"{ref.name} vs {qry.name}, tolerance {tol:g} ({ref.positions.kind})")
    common.print_table(
        rows,
        ["method", "window_ms", "recall@1", "recall@5", "recall@10", "recall@20", "pr_auc"]
        + ["recall@99%precision", "chance_recall@1", "n_ref", "n_query", "seconds"],
    )
    print()
    common.print_table(
        summary, ["scope", "method", "mean_recall@1", "best_baseline", "ratio_vs_best_baseline"]
    )
    paths = common.write_table(rows, out, NAME) + common.write_table(summary, out, "summary")
    png = out / f"{NAME}.png"
    plot_recall_vs_window(rows, path=png, title=f"Recall@1 vs window ({ref.name} vs {qry.name})")
    paths.append(png)
    # precision-recall of every method at the shortest window (confidence: best score)
    w0 = min(r["window_us"] for r in rows)
    curves = {
        m: precision_recall(result.correct[(m, w)], c)
        for (m, w), c in result.confidence.items()
        if w == w0
    }
    pr_png = out / "pr_curves.png"
    plot_pr_curves(curves, path=pr_png, title=f"Precision-recall, {w0 / 1000:g} ms windows")
    paths.append(pr_png)
    common.report(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
