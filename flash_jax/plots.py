"""Plots of the evaluation: Recall@1 vs window size, TCM CDF, subsampling, event statistics.

Headless: figures are built as :class:`matplotlib.figure.Figure` objects with
the Agg canvas, never through ``pyplot`` (no global figure state, no GUI,
nothing to ``show``). Every function returns its Figure and, given ``path``,
saves a PNG atomically (written to a temporary file in the same folder, then
``os.replace``-d over ``path``), so a crash never leaves a half-written image.

Inputs are plain Python data:

* a **tidy table**: a list of dicts, one per (method, window) run, with keys
  ``method``, ``window_ms``, ``recall@1``, ``recall@5``, ``tcm_cdf@1ms``,
  ``n_ref``, ``n_query``, ``seconds`` (only the keys a plot needs must exist);
* the rows of :func:`flash_jax.metrics.subsampling_study` and
  :func:`flash_jax.metrics.event_statistics`, optionally tagged with a
  ``method`` / ``dataset`` key.

Recalls and CDFs (fractions in ``[0, 1]``) are drawn in percent.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from .atomic import atomic_path
from .metrics import tcm_cdf, tcm_horizon_windows
from .windows import as_window_us

__all__ = [
    "event_statistics_markdown",
    "plot_event_statistics",
    "plot_pr_curves",
    "plot_similarity_matrix",
    "plot_recall_vs_subsampling",
    "plot_recall_vs_window",
    "plot_tcm_cdf",
    "save_figure",
]

_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">")


def _new_figure(figsize=(6.4, 4.2)) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path, *, dpi: int = 150) -> Path:
    """Save ``fig`` as a PNG at ``path`` atomically (temp file + ``os.replace``).

    Args:
      fig: the figure.
      path: destination file (its folder must exist).
      dpi: resolution.

    Returns:
      The destination as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise ValueError(f"cannot save {path}: folder {path.parent} does not exist")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)
    return path


def _finish(fig: Figure, path, dpi: int) -> Figure:
    if path is not None:
        save_figure(fig, path, dpi=dpi)
    return fig


def _check_rows(rows, needed: Sequence[str], what: str) -> list[dict]:
    if isinstance(rows, Mapping) or not isinstance(rows, Sequence | np.ndarray):
        raise TypeError(f"{what} must be a list of dicts (rows), got {type(rows).__name__}")
    rows = list(rows)
    if not rows:
        raise ValueError(f"{what} is empty: nothing to plot")
    for i, row in enumerate(rows):
        if not isinstance(row, Mapping):
            raise TypeError(f"{what}[{i}] must be a dict, got {type(row).__name__}")
        missing = [k for k in needed if k not in row]
        if missing:
            raise ValueError(f"{what}[{i}] lacks the key(s) {missing}; it has {sorted(row)}")
    return rows


def _groups(rows: list[dict], key: str) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for row in rows:
        out.setdefault(str(row.get(key, "")), []).append(row)
    return out


def _has_windows(row) -> bool:
    """Whether an event-statistics row has means (at least one complete window)."""
    mean = row["mean_events"]
    return row.get("n_windows", 1) != 0 and mean is not None and np.isfinite(float(mean))


def _no_window_text(row) -> str:
    span = row.get("span_us")
    within = "" if span is None else f" in the stream's {span:,} us"
    return f"no complete window fits{within}"


def _ms_label(v: float, _pos=None) -> str:
    return f"{v:g}"


def _style_axes(ax, *, legend: bool) -> None:
    ax.grid(True, which="major", alpha=0.4)
    ax.grid(True, which="minor", alpha=0.15)
    if legend:
        ax.legend(frameon=False, fontsize="small")


def plot_recall_vs_window(
    rows,
    *,
    metric: str = "recall@1",
    path=None,
    title: str | None = None,
    dpi: int = 150,
) -> Figure:
    """Recall vs window size, one line per method, log x axis (the paper's figure).

    A method drawn over fewer windows than another (e.g. the count baselines
    from 1 ms only) has a shorter line; every window drawn has a labelled tick.

    Args:
      rows: tidy table (list of dicts with ``method``, ``window_ms`` and
        ``metric``).
      metric: which column to draw (``"recall@1"``, ``"recall@5"``,
        ``"tcm_cdf@1ms"``, ...); fractions, drawn in percent.
      path: optional PNG destination.
      title: optional title.
      dpi: PNG resolution.

    Returns:
      The Figure.
    """
    rows = _check_rows(rows, ("method", "window_ms", metric), "rows")
    fig = _new_figure()
    ax = fig.add_subplot()
    for i, (method, group) in enumerate(_groups(rows, "method").items()):
        group = sorted(group, key=lambda r: float(r["window_ms"]))
        x = np.array([float(r["window_ms"]) for r in group])
        y = 100.0 * np.array([float(r[metric]) for r in group])
        ax.plot(x, y, marker=_MARKERS[i % len(_MARKERS)], ms=4, lw=1.4, label=method)
    ax.set_xscale("log")
    ax.set_xticks(sorted({float(r["window_ms"]) for r in rows}))  # a tick per window drawn
    ax.xaxis.set_major_formatter(FuncFormatter(_ms_label))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("window size (ms, log scale)")
    ax.set_ylabel(f"{metric.replace('recall', 'Recall')} (%)")
    ax.set_ylim(bottom=0)
    if title:
        ax.set_title(title, fontsize="medium")
    _style_axes(ax, legend=True)
    return _finish(fig, path, dpi)


def plot_tcm_cdf(
    correct_by_method: Mapping[str, np.ndarray],
    *,
    window_us,
    horizon_ms: float = 1.0,
    max_ms: float | None = None,
    path=None,
    title: str | None = None,
    dpi: int = 150,
) -> Figure:
    """The CDF of the time between correct matches, one step curve per method.

    ``F(tau)`` is normalised by all queries, as Recall@1 is, so each
    curve ends at that method's Recall@1. A dashed vertical line marks the
    horizon (the headline "CDF at 1 ms").

    Args:
      correct_by_method: method name -> bool ``(N,)`` top-1 correctness in
        traverse order (the CDF of that whole sequence), or -> a
        ``(taus, F)`` pair: the CDF already evaluated at int ``taus``
        (windows, increasing), e.g. by
        :func:`flash_jax.metrics.tcm_cdf_subset` from runs of queries with
        lead-in (``N`` is then not shown).
      window_us: the window duration of these queries, microseconds.
      horizon_ms: where to draw the horizon line, milliseconds.
      max_ms: right end of the x axis, milliseconds; default
        ``max(10 * horizon, largest TCM)`` capped at what the data reach.
      path: optional PNG destination.
      title: optional title.
      dpi: PNG resolution.

    Returns:
      The Figure.
    """
    if not isinstance(correct_by_method, Mapping) or not correct_by_method:
        raise ValueError("correct_by_method must be a non-empty dict: method -> correctness")
    window_ms = float(as_window_us(window_us)) / 1000.0
    tau_h = tcm_horizon_windows(window_us, horizon_ms=horizon_ms)
    fig = _new_figure()
    ax = fig.add_subplot()
    curves = []
    for method, correct in correct_by_method.items():
        if isinstance(correct, tuple):
            taus, cdf = (np.asarray(v, dtype=np.float64) for v in correct)
            if taus.shape != cdf.shape or taus.ndim != 1 or np.any(np.diff(taus) <= 0):
                raise ValueError(
                    f"{method}: a (taus, F) curve needs 1-D arrays of one shape, taus increasing"
                )
            below = np.flatnonzero(taus <= tau_h)
            at_h = float(cdf[below[-1]]) if below.size else 0.0
            curves.append((method, taus * window_ms, cdf, at_h, None))
            continue
        steps, cdf = tcm_cdf(correct)
        at_h = float(tcm_cdf(correct, [tau_h])[1][0])
        curves.append((method, steps * window_ms, cdf, at_h, len(np.asarray(correct))))
    reach = max((float(c[1][-1]) for c in curves if c[1].size), default=0.0)
    right = max_ms if max_ms is not None else max(10.0 * horizon_ms, min(reach, 100 * horizon_ms))
    for method, x_ms, cdf, at_h, n in curves:
        # Start at (0, 0) and hold the last level to the right edge of the axes.
        x = np.concatenate([[0.0], x_ms, [max(right, float(x_ms[-1]) if x_ms.size else 0.0)]])
        y = 100.0 * np.concatenate([[0.0], cdf, [cdf[-1] if cdf.size else 0.0]])
        label = f"{method} (F({horizon_ms:g} ms) = {100 * at_h:.2f} %"
        label += ")" if n is None else f", N = {n})"
        ax.step(x, y, where="post", lw=1.4, label=label)
    ax.axvline(horizon_ms, color="0.3", ls="--", lw=1)
    ax.annotate(
        f"{horizon_ms:g} ms",
        (horizon_ms, 1.0),
        xycoords=("data", "axes fraction"),
        xytext=(3, -12),
        textcoords="offset points",
        fontsize="small",
        color="0.3",
    )
    ax.set_xlim(0, right)
    ax.set_ylim(bottom=0)
    ax.set_xlabel(f"time between correct matches (ms; window {window_ms:g} ms)")
    ax.set_ylabel("CDF, fraction of all queries (%)")
    if title:
        ax.set_title(title, fontsize="medium")
    _style_axes(ax, legend=True)
    return _finish(fig, path, dpi)


def plot_pr_curves(
    curves: Mapping,
    *,
    path=None,
    title: str | None = None,
    dpi: int = 150,
) -> Figure:
    """Precision-recall curves, one per method (:func:`flash_jax.precision_recall`).

    Recall is over all queries, so each curve ends at that method's Recall@1;
    the legend gives the AUC and the recall at 99 % precision.

    Args:
      curves: method -> :class:`~flash_jax.precision_recall.PrecisionRecall`.
      path: optional PNG destination.
      title: optional title.
      dpi: PNG resolution.

    Returns:
      The Figure.
    """
    if not isinstance(curves, Mapping) or not curves:
        raise ValueError("curves must be a non-empty dict: method -> PrecisionRecall")
    fig = _new_figure()
    ax = fig.add_subplot()
    for i, (method, c) in enumerate(curves.items()):
        if not all(hasattr(c, a) for a in ("recall", "precision", "auc")):
            raise TypeError(f"{method}: expected a PrecisionRecall, got {type(c).__name__}")
        r = 100.0 * np.concatenate([[0.0], c.recall])
        pr = 100.0 * np.concatenate([[c.precision[0]], c.precision])
        label = f"{method} (AUC {c.auc():.3f}, R@99%P {100 * c.recall_at_precision(0.99):.1f} %)"
        ax.step(
            r,
            pr,
            where="pre",
            lw=1.4,
            marker=_MARKERS[i % len(_MARKERS)],
            ms=3,
            markevery=max(1, len(r) // 8),
            label=label,
        )
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 102)
    ax.set_xlabel("recall (% of all queries)")
    ax.set_ylabel("precision (%)")
    if title:
        ax.set_title(title, fontsize="medium")
    _style_axes(ax, legend=True)
    return _finish(fig, path, dpi)


def _check_marks(name: str, marks, n_query: int) -> np.ndarray | None:
    """``marks`` (None, or one reference index per query) as int64 ``(n_query,)``."""
    if marks is None:
        return None
    arr = np.asarray(marks)
    if not np.issubdtype(arr.dtype, np.integer) or arr.shape != (n_query,):
        raise ValueError(
            f"{name} must hold one integer reference index per query ({n_query},), "
            f"got dtype {arr.dtype} shape {arr.shape}"
        )
    return arr.astype(np.int64)


def plot_similarity_matrix(
    scores,
    *,
    true_match=None,
    higher_is_better: bool = True,
    ref_index=None,
    best_match=None,
    closest_ref=None,
    best_label: str = "best match",
    path=None,
    title: str | None = None,
    dpi: int = 150,
) -> Figure:
    """A query x reference score matrix as an image, with the ground truth and the answers marked.

    Rows are queries (``scores[query, ref]``), columns references; bright =
    similar. For small matrices only (e.g. a few hundred queries against
    every k-th reference): the search itself never builds one. A legend
    under the axes names every mark.

    Args:
      scores: float ``(n_query, n_ref)``; similarities (``higher_is_better``)
        or distances (drawn so that bright = similar in both cases).
      true_match: optional bool ``(n_query, n_ref)``, the ground truth (the
        pairs within tolerance), outlined in red.
      higher_is_better: the scores' orientation.
      ref_index: optional int ``(n_ref,)``, increasing: the columns' indices
        in the full database (the x axis), default ``0 .. n_ref - 1``.
      best_match: optional int ``(n_query,)``: each query's answer, a
        database index (x axis units; it need not be a drawn column, e.g.
        the search's best match over the whole database); a white dot.
      closest_ref: optional int ``(n_query,)``: each query's true match, the
        reference closest in position (database index); a red ring.
      best_label: the legend's name of ``best_match``.
      path: optional PNG destination.
      title: optional title (``"\\n"`` breaks lines; keep each line short:
        the figure is 6.4 inches wide).
      dpi: PNG resolution.

    Returns:
      The Figure.

    Raises:
      ValueError: an empty or non-2-D ``scores``, or a ``true_match``,
        ``ref_index``, ``best_match`` or ``closest_ref`` of the wrong shape.
    """
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2 or not s.size:
        raise ValueError(f"scores must be a non-empty (n_query, n_ref) matrix, got {s.shape}")
    img = s if higher_is_better else -s
    cols = np.arange(s.shape[1]) if ref_index is None else np.asarray(ref_index)
    if cols.shape != (s.shape[1],):
        raise ValueError(f"ref_index must have {s.shape[1]} entries, got {cols.shape}")
    best = _check_marks("best_match", best_match, s.shape[0])
    closest = _check_marks("closest_ref", closest_ref, s.shape[0])
    fig = _new_figure((6.4, 5.4))
    ax = fig.add_subplot()
    extent = (float(cols[0]) - 0.5, float(cols[-1]) + 0.5, s.shape[0] - 0.5, -0.5)
    im = ax.imshow(img, aspect="auto", interpolation="nearest", cmap="viridis", extent=extent)
    handles = []
    if true_match is not None:
        gt = np.asarray(true_match, dtype=bool)
        if gt.shape != s.shape:
            raise ValueError(f"true_match has shape {gt.shape}, scores {s.shape}")
        if gt.any():
            xs = np.linspace(extent[0], extent[1], s.shape[1])
            ys = np.arange(s.shape[0])
            ax.contour(xs, ys, gt.astype(float), levels=[0.5], colors="red", linewidths=0.8)
            handles.append(Line2D([], [], color="red", lw=0.8, label="true-match band"))
    rows = np.arange(s.shape[0])
    if closest is not None:
        handles.append(
            ax.scatter(
                closest,
                rows,
                s=22,
                facecolors="none",
                edgecolors="red",
                linewidths=0.9,
                label="true match (closest)",
            )
        )
    if best is not None:
        handles.append(
            ax.scatter(
                best, rows, s=7, c="white", edgecolors="black", linewidths=0.3, label=best_label
            )
        )
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    fig.colorbar(im, ax=ax, label="score" if higher_is_better else "-distance")
    ax.set_xlabel("reference window (database index)")
    ax.set_ylabel("query (evaluated, traverse order)")
    if handles:
        fig.legend(
            handles=handles,
            loc="outside lower center",
            ncols=len(handles),
            fontsize="small",
            frameon=False,
        )
    if title:
        ax.set_title(title, fontsize="medium")
    return _finish(fig, path, dpi)


def plot_recall_vs_subsampling(
    rows,
    *,
    path=None,
    title: str | None = None,
    dpi: int = 150,
) -> Figure:
    """Recall@1 vs database subsampling factor (log2 x axis), one line per method.

    Args:
      rows: rows of :func:`flash_jax.metrics.subsampling_study` (``factor``,
        ``recall@1``), optionally with a ``method`` key to draw several
        methods; or a dict method -> such rows.
      path: optional PNG destination.
      title: optional title.
      dpi: PNG resolution.

    Returns:
      The Figure.
    """
    if isinstance(rows, Mapping):
        rows = [dict(r, method=m) for m, rs in rows.items() for r in rs]
    rows = _check_rows(rows, ("factor", "recall@1"), "rows")
    fig = _new_figure()
    ax = fig.add_subplot()
    groups = _groups(rows, "method")
    for i, (method, group) in enumerate(groups.items()):
        group = sorted(group, key=lambda r: int(r["factor"]))
        x = np.array([int(r["factor"]) for r in group])
        y = 100.0 * np.array([float(r["recall@1"]) for r in group])
        ax.plot(x, y, marker=_MARKERS[i % len(_MARKERS)], ms=4, lw=1.4, label=method or None)
    ax.set_xscale("log", base=2)
    ax.xaxis.set_major_locator(LogLocator(base=2))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _p: f"{v:g}"))
    ax.set_xlabel("database subsampling factor (every k-th reference, log scale)")
    ax.set_ylabel("Recall@1 (%)")
    ax.set_ylim(bottom=0)
    if title:
        ax.set_title(title)
    _style_axes(ax, legend=any(groups))
    return _finish(fig, path, dpi)


def plot_event_statistics(
    rows,
    *,
    path=None,
    title: str | None = None,
    dpi: int = 150,
) -> Figure:
    """Mean events and active pixels per window vs window size, plus the table.

    Left: log-log curves (solid = events, dashed = active downsampled pixels)
    per ``dataset``; right: the numbers as a table (the paper's layout).

    Args:
      rows: rows of :func:`flash_jax.metrics.event_statistics` (``window_ms``,
        ``mean_events``, ``mean_active_pixels``), optionally with a
        ``dataset`` key; rows without a complete window (means ``None``) are
        left out of the curves and read ``no window`` in the table.
      path: optional PNG destination.
      title: optional title.
      dpi: PNG resolution.

    Returns:
      The Figure.
    """
    rows = _check_rows(rows, ("window_ms", "mean_events", "mean_active_pixels"), "rows")
    fig = _new_figure(figsize=(11.0, 4.2))
    ax, tab = fig.subplots(1, 2, width_ratios=[1.1, 1.0])
    groups = _groups(rows, "dataset")
    for i, (dataset, group) in enumerate(groups.items()):
        group = sorted((r for r in group if _has_windows(r)), key=lambda r: float(r["window_ms"]))
        x = np.array([float(r["window_ms"]) for r in group])
        ev = np.array([float(r["mean_events"]) for r in group])
        act = np.array([float(r["mean_active_pixels"]) for r in group])
        color = f"C{i % 10}"
        name = f"{dataset}: " if dataset else ""
        ax.plot(x, ev, marker="o", ms=4, color=color, label=f"{name}events")
        ax.plot(x, act, marker="s", ms=4, ls="--", color=color, label=f"{name}active pixels")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_major_formatter(FuncFormatter(_ms_label))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("window size (ms, log scale)")
    ax.set_ylabel("mean per window (log scale)")
    _style_axes(ax, legend=True)

    tab.axis("off")
    header = ["window (ms)"]
    for dataset in groups:
        name = f"{dataset} " if dataset else ""
        header += [f"{name}events", f"{name}active"]
    windows = sorted({float(r["window_ms"]) for r in rows})
    cells = []
    for w in windows:
        line = [f"{w:g}"]
        for group in groups.values():
            match = [r for r in group if float(r["window_ms"]) == w]
            if match and not _has_windows(match[0]):
                line += ["no window", "-"]
            elif match:
                line += [
                    f"{float(match[0]['mean_events']):.2f}",
                    f"{float(match[0]['mean_active_pixels']):.2f}",
                ]
            else:
                line += ["", ""]
        cells.append(line)
    table = tab.table(cellText=cells, colLabels=header, loc="center", cellLoc="right")
    table.auto_set_font_size(False)
    table.set_fontsize(8)
    table.scale(1.0, 1.25)
    if title:
        fig.suptitle(title)
    return _finish(fig, path, dpi)


def event_statistics_markdown(rows) -> str:
    """The event-statistics rows as a Markdown table (window, events, active, active %).

    Args:
      rows: rows of :func:`flash_jax.metrics.event_statistics`, optionally
        with a ``dataset`` key (one column group per dataset).

    Returns:
      The table as a string, one line per window size; a window longer than
      the stream (no complete window, means ``None``) reads ``no complete
      window fits`` with the stream's span, never ``nan``.
    """
    rows = _check_rows(rows, ("window_ms", "mean_events", "mean_active_pixels"), "rows")
    groups = _groups(rows, "dataset")
    header = ["window ms"]
    for dataset in groups:
        name = f"{dataset} " if dataset else ""
        header += [f"{name}events", f"{name}active", f"{name}active %"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for w in sorted({float(r["window_ms"]) for r in rows}):
        line = [f"{w:g}"]
        for group in groups.values():
            match = [r for r in group if float(r["window_ms"]) == w]
            if match and not _has_windows(match[0]):
                line += [_no_window_text(match[0]), "-", "-"]
            elif match:
                r = match[0]
                frac = r.get("active_fraction")
                line += [
                    f"{float(r['mean_events']):.2f}",
                    f"{float(r['mean_active_pixels']):.2f}",
                    "" if frac is None else f"{100 * float(frac):.2f}",
                ]
            else:
                line += ["", "", ""]
        lines.append("| " + " | ".join(line) + " |")
    return "\n".join(lines) + "\n"
