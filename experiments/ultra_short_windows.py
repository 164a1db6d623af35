"""Recall@1 of Flash at ultra-short windows, 15.625-125 us (the paper's Fig. "ultra-short windows").

The paper's temporal lower bound: even at ~15 us (a few to tens of events)
Flash is above random chance. Chance is the expected Recall@1 of a uniformly
random reference: per query the fraction of the database within the
tolerance, averaged over the queries (``chance_recall@1`` of every
:func:`flash_jax.evaluate` row, exact over all references).

    python experiments/ultra_short_windows.py
    python experiments/ultra_short_windows.py --methods flash,flash-norac,zoom
    python experiments/ultra_short_windows.py --dataset qcr --root ~/data/qcr \
        --reference bags_2021-08-19-08-25-42 --query bags_2021-08-19-08-28-43

Writes ``ultra_short_windows.{csv,json,png}``.
"""

from __future__ import annotations

import _common as common  # experiments/ is on sys.path when run as a script

from flash_jax.plots import plot_recall_vs_window

NAME = "ultra_short_windows"
WINDOWS = ("15.625us", "31.25us", "62.5us", "125us")


def main(argv=None) -> int:
    p = common.parser(__doc__.splitlines()[0])
    p.add_argument("--windows", type=common.windows_arg, default=list(WINDOWS))
    p.add_argument("--methods", type=common.methods_arg, default=["flash"])
    common.add_subset_options(p)
    args = p.parse_args(argv)
    out = common.out_dir(args, NAME)
    ref, qry = common.load_pair(args)
    kind = ref.positions.kind
    result, tol = common.evaluate(
        args, ref, qry, windows=args.windows, label="ultra-short", top_n=20
    )
    rows = [
        {**r, "ratio_vs_chance": common.ratio(r["recall@1"], r["chance_recall@1"])}
        for r in result.rows
    ]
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
