"""Plots: each function returns a Figure and writes a non-empty PNG (size and shape, not pixels)."""

import os

import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.image import imread

from flash_jax.events import make_events
from flash_jax.metrics import event_statistics, subsampling_study
from flash_jax.plots import (
    event_statistics_markdown,
    plot_event_statistics,
    plot_recall_vs_subsampling,
    plot_recall_vs_window,
    plot_tcm_cdf,
    save_figure,
)

TIDY = [
    {
        "method": m,
        "window_ms": w,
        "recall@1": r,
        "recall@5": min(1.0, 1.5 * r),
        "tcm_cdf@1ms": r / 2,
        "n_ref": 100,
        "n_query": 50,
        "seconds": 0.1,
    }
    for m, scale in (("Flash", 1.0), ("Zoom", 0.8), ("SAD", 0.2))
    for w, r in ((0.015625, 0.05), (0.125, 0.2), (1.0, 0.4), (10.0, 0.6), (100.0, 0.7))
    for r in [r * scale]
]


def _check_png(path, min_width=300):
    assert path.exists() and path.stat().st_size > 5_000
    img = imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    assert img.shape[1] >= min_width and img.shape[0] >= 200
    # No temporary files left behind by the atomic save.
    assert [p.name for p in path.parent.iterdir() if p.name.startswith(".")] == []
    return img


def test_recall_vs_window(tmp_path):
    path = tmp_path / "recall.png"
    fig = plot_recall_vs_window(TIDY, path=path, title="synthetic")
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log"
    assert len(ax.get_lines()) == 3
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["Flash", "Zoom", "SAD"]
    assert "ms" in ax.get_xlabel() and "%" in ax.get_ylabel()
    _check_png(path)
    fig5 = plot_recall_vs_window(TIDY, metric="recall@5")
    assert "Recall@5" in fig5.axes[0].get_ylabel()


def test_tcm_cdf(tmp_path):
    rng = np.random.default_rng(0)
    correct = {
        "Flash": rng.random(400) < 0.4,
        "SAD": rng.random(400) < 0.05,
        "none": np.zeros(400, bool),
    }
    path = tmp_path / "tcm.png"
    fig = plot_tcm_cdf(correct, window_us=125, path=path)
    ax = fig.axes[0]
    assert len(ax.get_legend().get_texts()) == 3
    assert "F(1 ms)" in ax.get_legend().get_texts()[0].get_text()
    _check_png(path)
    # Fractional windows work too.
    plot_tcm_cdf({"Flash": correct["Flash"]}, window_us="15.625us", max_ms=2.0)


def test_tcm_cdf_from_evaluated_curves():
    # F at taus 0..16 windows of 0.125 ms; the label reads F at tau = 8 (1 ms)
    taus = np.arange(17)
    cdf = np.minimum(taus, 10) / 100.0
    fig = plot_tcm_cdf({"Flash": (taus, cdf)}, window_us=125, max_ms=2.0)
    label = fig.axes[0].get_legend().get_texts()[0].get_text()
    assert "F(1 ms) = 8.00 %" in label and "N =" not in label
    with pytest.raises(ValueError, match="taus increasing"):
        plot_tcm_cdf({"Flash": (taus[::-1], cdf)}, window_us=125)


def test_recall_vs_subsampling(tmp_path):
    refs = np.linspace(0, 100, 256)
    queries = np.linspace(0.3, 99.7, 40)

    def match(idx):
        return np.argmin(np.abs(refs[idx][None, :] - queries[:, None]), axis=1)

    rows = subsampling_study(
        match,
        queries,
        refs,
        tolerance=1.0,
        kind="percent",
        factors=(1, 2, 4, 8, 16, 32, 64, 128, 256),
    )
    path = tmp_path / "sub.png"
    fig = plot_recall_vs_subsampling({"Flash": rows, "Zoom": rows[:5]}, path=path)
    assert len(fig.axes[0].get_lines()) == 2
    _check_png(path)
    plot_recall_vs_subsampling(rows)  # a single unnamed method


def test_event_statistics_plot_and_table(tmp_path):
    rng = np.random.default_rng(0)
    n = 2000
    ev = make_events(
        np.sort(rng.integers(0, 20_000, n)),
        rng.integers(0, 346, n),
        rng.integers(0, 260, n),
        rng.integers(0, 2, n),
        sensor_size=(346, 260),
    )
    sizes = [15.625, 31.25, 62.5, 125, 250, 500, 750, 1000]
    rows = [dict(r, dataset="A") for r in event_statistics(ev, sizes, sensor_size=(346, 260))]
    rows += [dict(r, dataset="B", mean_events=2 * r["mean_events"]) for r in rows]
    path = tmp_path / "stats.png"
    fig = plot_event_statistics(rows, path=path)
    assert len(fig.axes[0].get_lines()) == 4
    _check_png(path, min_width=800)
    md = event_statistics_markdown(rows)
    lines = md.strip().splitlines()
    assert len(lines) == 2 + len(sizes)
    assert lines[0].startswith("| window ms | A events | A active | A active % | B events")
    assert lines[2].startswith("| 0.015625 |")


def test_event_statistics_window_longer_than_the_stream(tmp_path):
    ev = make_events([0, 3, 9], [0, 1, 2], [0, 0, 0], [1, 0, 1], sensor_size=(4, 4))
    rows = event_statistics(ev, [5, 1e30], sensor_size=(4, 4), frame_size=(2, 2))
    assert rows[1]["n_windows"] == 0 and rows[1]["mean_events"] is None
    fig = plot_event_statistics(rows, path=tmp_path / "s.png")
    (events_line, _) = fig.axes[0].get_lines()
    assert events_line.get_xdata().tolist() == [0.005]  # the 1e30 us row has no point
    md = event_statistics_markdown(rows)
    assert "| 1e+27 | no complete window fits in the stream's 10 us | - | - |" in md
    assert "| 0.005 | 1.50 |" in md and "nan" not in md


def test_save_is_atomic_and_overwrites(tmp_path):
    path = tmp_path / "fig.png"
    path.write_bytes(b"old")
    fig = plot_recall_vs_window(TIDY)
    save_figure(fig, path)
    assert path.stat().st_size > 5_000
    with pytest.raises(ValueError, match="does not exist"):
        save_figure(fig, tmp_path / "missing" / "fig.png")
    assert sorted(os.listdir(tmp_path)) == ["fig.png"]


@pytest.mark.parametrize(
    "call, exc",
    [
        (lambda: plot_recall_vs_window([]), ValueError),
        (lambda: plot_recall_vs_window([{"method": "Flash"}]), ValueError),
        (lambda: plot_recall_vs_window({"method": "Flash"}), TypeError),
        (lambda: plot_tcm_cdf({}, window_us=125), ValueError),
        (lambda: plot_event_statistics([{"window_ms": 1.0}]), ValueError),
    ],
    ids=["empty", "missing-keys", "dict-not-rows", "tcm-empty", "stats-missing"],
)
def test_plot_validation(call, exc):
    with pytest.raises(exc):
        call()


def test_pr_curves_and_similarity_matrix(tmp_path):
    from flash_jax.plots import plot_pr_curves, plot_similarity_matrix
    from flash_jax.precision_recall import precision_recall

    correct = np.array([True, False, True, True, False])
    conf = np.array([0.9, 0.8, 0.8, 0.5, 0.1])
    path = tmp_path / "pr.png"
    fig = plot_pr_curves({"Flash": precision_recall(correct, conf)}, path=path)
    label = fig.axes[0].get_legend().get_texts()[0].get_text()
    # AUC of the hand case of test_precision_recall: 0.2 + 0.2 * 2/3 + 0.2 * 3/4
    assert f"AUC {0.2 + 0.2 * 2 / 3 + 0.15:.3f}" in label
    _check_png(path)
    scores = np.arange(12.0).reshape(3, 4)
    gt = np.eye(3, 4, dtype=bool)
    path = tmp_path / "sim.png"
    fig = plot_similarity_matrix(scores, true_match=gt, ref_index=[0, 10, 20, 30], path=path)
    _check_png(path)
    img = fig.axes[0].images[0].get_array()
    np.testing.assert_array_equal(img, scores)
    fig = plot_similarity_matrix(scores, higher_is_better=False)
    np.testing.assert_array_equal(fig.axes[0].images[0].get_array(), -scores)
    with pytest.raises(ValueError, match="true_match"):
        plot_similarity_matrix(scores, true_match=gt[:2])
    with pytest.raises(ValueError, match="non-empty"):
        plot_pr_curves({})


def test_similarity_matrix_marks_best_and_true_matches(tmp_path):
    from flash_jax.plots import plot_similarity_matrix

    scores = np.array([[0.0, 5.0, 1.0], [2.0, 0.0, 3.0]])
    cols = [0, 10, 20]
    fig = plot_similarity_matrix(
        scores,
        true_match=np.array([[False, True, False], [False, False, True]]),
        ref_index=cols,
        best_match=np.array([10, 17]),  # 17: a database index between the drawn columns
        closest_ref=np.array([10, 20]),
        best_label="Flash's best match",
        # the demo's title at its longest (a 60 s traverse at 0.125 ms)
        title="Flash S_w (RAC), 0.125 ms windows, tolerance 0.5 (metres)\n"
        "100 queries x 1,500 references (step 320 of 479,995)",
        path=tmp_path / "sim.png",
    )
    _check_png(tmp_path / "sim.png")
    ax = fig.axes[0]
    # the marks sit at (database index, query row): one per query, in x-axis units
    offsets = {c.get_label(): c.get_offsets().tolist() for c in ax.collections if c.get_label()}
    assert offsets["Flash's best match"] == [[10.0, 0.0], [17.0, 1.0]]
    assert offsets["true match (closest)"] == [[10.0, 0.0], [20.0, 1.0]]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["true-match band", "true match (closest)", "Flash's best match"]
    # the legend and the two-line title lie inside the figure (nothing cut off at the edges)
    fig.canvas.draw()
    width = fig.bbox.width
    for artist in (fig.legends[0], ax.title):
        box = artist.get_window_extent()
        assert 0 <= box.x0 and box.x1 <= width, (artist, box, width)
    with pytest.raises(ValueError, match="best_match must hold one integer"):
        plot_similarity_matrix(scores, best_match=[1, 2, 3])
    with pytest.raises(ValueError, match="closest_ref must hold one integer"):
        plot_similarity_matrix(scores, closest_ref=np.array([0.5, 1.0]))
