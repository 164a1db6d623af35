"""Recall@1 of Flash at ultra-short windows, 15.625-125 us (the paper's Fig. "ultra-short windows").

The paper's temporal lower bound: even at ~15 us (a few to tens of events)
Flash is above random chance. Chance is the expected Recall@1 of a uniformly
random reference: per query the fraction of the database within the
tolerance, averaged over the queries (estimated on at most
``--chance-refs`` evenly spaced references).

    python experiments/ultra_short_windows.py
    python experiments/ultra_short_windows.py --methods flash,flash-norac,zoom
    python experiments/ultra_short_windows.py --dataset qcr --root ~/data/qcr \
        --reference bags_2021-08-19-08-25-42 --query bags_2021-08-19-08-28-43

Writes ``ultra_short_windows.{csv,json,png}``.
"""

from __future__ import annotations

import _common as common  # experiments/ is on sys.path when run as a script
import numpy as np

import flash_jax as fj
from flash_jax.plots import plot_recall_vs_window

NAME = "ultra_short_windows"
WINDOWS = ("15.625us", "31.25us", "62.5us", "125us")


def chance_recall(query_pos, ref_pos, *, tolerance, kind, max_refs=20000) -> float:
    """Expected Recall@1 of a uniformly random reference (mean fraction of true matches)."""
    ref_pos = np.asarray(ref_pos)
    step = max(1, -(-len(ref_pos) // max_refs))
    ref_pos = ref_pos[::step]
    fractions = []
    for chunk in np.array_split(np.arange(len(ref_pos)), max(1, len(ref_pos) // 2048)):
        matched = np.broadcast_to(chunk, (len(query_pos), len(chunk)))
        ok = fj.match_is_correct(query_pos, ref_pos, matched, tolerance=tolerance, kind=kind)
        fractions.append(ok.sum(axis=1))
    return float(np.sum(fractions, axis=0).mean() / len(ref_pos))


def main(argv=None) -> int:
    p = common.parser(__doc__.splitlines()[0])
    p.add_argument("--windows", type=common.windows_arg, default=list(WINDOWS))
    p.add_argument("--methods", type=common.methods_arg, default=["flash"])
    p.add_argument("--chance-refs", type=int, default=20000, help="references for chance")
    common.add_subset_options(p)
    args = p.parse_args(argv)
    out = common.out_dir(args, NAME)
    ref, qry = common.load_pair(args)
    kind = ref.positions.kind
    subset = common.query_subset(args, qry)
    result, tol = common.evaluate(
        args, ref, qry, windows=args.windows, label="ultra-short", top_n=1
    )
    rows = []
    for w in args.windows:
        w_us = float(fj.as_window_us(w))
        ref_t = fj.window_grid(ref.events["t"], w).starts_us()
        q_t = fj.window_grid(qry.events["t"], w).starts_us()
        sel, _, _ = subset.select(q_t)
        chance = chance_recall(
            qry.positions.at(q_t[sel]),
            ref.positions.at(ref_t),
            tolerance=tol,
            kind=kind,
            max_refs=args.chance_refs,
        )
        for r in result.rows:
            if r["window_us"] == w_us:
                rows.append(
                    {
                        **r,
                        "chance_recall@1": chance,
                        "ratio_vs_chance": common.ratio(r["recall@1"], chance),
                    }
                )
    print(f"{ref.name} vs {qry.name}, tolerance {tol:g} ({kind})")
    common.print_table(
        rows, ["method", "window_ms", "recall@1", "chance_recall@1", "ratio_vs_chance", "n_ref"]
    )
    paths = common.write_table(rows, out, NAME)
    png = out / f"{NAME}.png"
    chance_rows = [
        {"method": "random chance", "window_ms": r["window_ms"], "recall@1": r["chance_recall@1"]}
        for r in rows
        if r["method"] == args.methods[0]
    ]
    plot_recall_vs_window(
        rows + chance_rows, path=png, title=f"Ultra-short windows ({ref.name} vs {qry.name})"
    )
    paths.append(png)
    common.report(paths)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
