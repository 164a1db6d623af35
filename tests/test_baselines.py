"""Tests for flash_jax.search.count (SAD / Zoom: CountIndex) and flash_jax.pixel_selection.

Every kernel result is compared with an independent Python-integer reference
(loops over pixels; exact keys; ties -> lowest index) on small random data.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flash_jax.pixel_selection import mean_sampling_pixels, random_pixels, variance_pixels
from flash_jax.search import CountIndex, count

H, W = 5, 7  # 35 pixels: not a multiple of the 64-pixel block

prepare_counts = CountIndex.build  # the layout, as these tests build it


def count_match(queries, index, *, masked=False, rac=False, k=None, query_batch=64):
    """``index`` searched as SAD (or Zoom with ``masked``) with these search fields."""
    return replace(index, masked=masked, query_batch=query_batch).search(queries, k=k, rac=rac)


def ref_keys(queries, refs, *, masked, rac, pixel_index=None, clip=None):
    """Exact integer ranking keys ``key[q][r]`` and distances, by Python loops."""
    nq, nr = len(queries), len(refs)
    qf = queries.reshape(nq, -1).astype(np.int64)
    rf = refs.reshape(nr, -1).astype(np.int64)
    pix = range(qf.shape[1]) if pixel_index is None else [int(p) for p in pixel_index]
    keys, dist = [], []
    for q in range(nq):
        q_act = int(np.count_nonzero(qf[q]))
        krow, drow = [], []
        for r in range(nr):
            r_act = int(np.count_nonzero(rf[r]))
            d = 0
            for p in pix:
                a, b = int(qf[q, p]), int(rf[r, p])
                if clip is not None:
                    a, b = min(a, clip), min(b, clip)
                if masked and qf[q, p] == 0:
                    continue
                d += abs(a - b)
            key = d * max(r_act, q_act) if rac else d
            krow.append(key)
            drow.append(d * max(r_act, q_act) / max(q_act, 1) if rac else float(d))
        keys.append(krow)
        dist.append(drow)
    return keys, np.asarray(dist)


def ref_rank(keys, k):
    return np.asarray([sorted(range(len(row)), key=lambda r: (row[r], r))[:k] for row in keys])


def random_counts(rng, n, density=0.4, high=4, shape=(H, W), dtype=np.uint8):
    vals = rng.integers(1, high + 1, (n, *shape))
    return np.where(rng.random((n, *shape)) < density, vals, 0).astype(dtype)


KERNELS = {"sad": (False, False), "zoom-norac": (True, False), "zoom": (True, True)}


@pytest.mark.parametrize("kind", list(KERNELS))
@pytest.mark.parametrize("k", [None, 3])
def test_kernel_matches_python_reference(kind, k):
    masked, rac = KERNELS[kind]
    rng = np.random.default_rng(1)
    refs = random_counts(rng, 37)  # 37 = 4 chunks of 8, the last one padded
    refs[20] = refs[3]  # exact duplicates: ties across chunks
    queries = np.concatenate([random_counts(rng, 9), refs[[3, 11]], np.zeros((1, H, W), np.uint8)])
    prepared = prepare_counts(refs, ref_chunk=8)
    idx, score = count_match(queries, prepared, masked=masked, rac=rac, k=k, query_batch=4)
    keys, dist = ref_keys(queries, refs, masked=masked, rac=rac)
    want = ref_rank(keys, 1 if k is None else k)
    if k is None:
        want = want[:, 0]
    np.testing.assert_array_equal(np.asarray(idx), want)
    picked = np.take_along_axis(dist, want.reshape(len(queries), -1), axis=1).reshape(want.shape)
    np.testing.assert_allclose(np.asarray(score), picked, rtol=1e-6)
    assert idx.dtype == np.int32 and score.dtype == np.float32


def test_sad_distances_are_exact_integers_uint16():
    rng = np.random.default_rng(2)
    refs = random_counts(rng, 10, high=3000, dtype=np.uint16)
    queries = random_counts(rng, 4, high=3000, dtype=np.uint16)
    idx, score = count_match(queries, prepare_counts(refs, ref_chunk=4), k=6)
    keys, _ = ref_keys(queries, refs, masked=False, rac=False)
    np.testing.assert_array_equal(np.asarray(idx), ref_rank(keys, 10)[:, :6])
    exact = np.sort(np.asarray(keys, np.int64), axis=1)[:, :6]
    np.testing.assert_array_equal(np.asarray(score).astype(np.int64), exact)


def test_pixel_subset_and_clip():
    rng = np.random.default_rng(3)
    refs = random_counts(rng, 19, high=20)
    queries = random_counts(rng, 5, high=20)
    pix = np.array([34, 0, 17, 5, 9])
    prepared = prepare_counts(refs, pixel_index=pix, clip=10, ref_chunk=4)
    idx, _ = count_match(queries, prepared, k=4)
    keys, _ = ref_keys(queries, refs, masked=False, rac=False, pixel_index=pix, clip=10)
    np.testing.assert_array_equal(np.asarray(idx), ref_rank(keys, 4))


@pytest.mark.parametrize("kind", list(KERNELS))
def test_identical_references_give_index_zero(kind):
    masked, rac = KERNELS[kind]
    rng = np.random.default_rng(4)
    refs = np.repeat(random_counts(rng, 1), 13, axis=0)
    queries = np.concatenate([random_counts(rng, 3), np.zeros((1, H, W), np.uint8)])
    idx, _ = count_match(queries, prepare_counts(refs, ref_chunk=4), masked=masked, rac=rac, k=5)
    np.testing.assert_array_equal(np.asarray(idx), np.tile(np.arange(5), (4, 1)))


@pytest.mark.parametrize("rac", [False, True], ids=["zoom-norac", "zoom"])
def test_empty_query_zoom_scores_zero_everywhere(rac):
    rng = np.random.default_rng(5)
    refs = random_counts(rng, 9)
    idx, score = count_match(
        np.zeros((2, H, W), np.uint8), prepare_counts(refs), masked=True, rac=rac, k=3
    )
    np.testing.assert_array_equal(np.asarray(idx), [[0, 1, 2]] * 2)
    np.testing.assert_array_equal(np.asarray(score), 0)


def test_empty_query_sad_picks_least_active_reference():
    refs = np.zeros((4, H, W), np.uint8)
    refs[0, 0, 0] = 3
    refs[1, 0, :2] = 1
    refs[2, 1, 1] = 2
    refs[3, 2, 2] = 5
    idx, score = count_match(np.zeros((1, H, W), np.uint8), prepare_counts(refs), k=4)
    np.testing.assert_array_equal(np.asarray(idx), [[1, 2, 0, 3]])  # 2, 2, 3, 5: tie -> 1 first
    np.testing.assert_array_equal(np.asarray(score), [[2, 2, 3, 5]])


def frame_with(active, value=1):
    f = np.zeros((H, W), np.uint8)
    f.reshape(-1)[:active] = value
    return f


@pytest.mark.parametrize(
    ("r_active", "weight"),
    [(4, 1), (5, 5 / 4), (0, 1), (3, 1), (35, 35 / 4)],
    ids=["R==Q", "R==Q+1", "R=0", "R<Q", "R=all"],
)
def test_zoom_weight_boundaries(r_active, weight):
    q = frame_with(4, value=2)  # |Q| = 4, counts 2
    r = frame_with(r_active, value=1)
    d = sum(abs(2 - int(v)) for v in r.reshape(-1)[:4])
    _, score = count_match(q[None], prepare_counts(r[None]), masked=True, rac=True)
    assert float(score[0]) == pytest.approx(d * weight, rel=1e-6)
    _, plain = count_match(q[None], prepare_counts(r[None]), masked=True, rac=False)
    assert float(plain[0]) == d


def test_zoom_ranking_is_exact_where_float32_would_tie():
    # keys D*max(|R|,|Q|) that differ by 1 while D*w' rounds to the same float32.
    h, w = 64, 90  # 5,760 pixels
    q = np.zeros((1, h, w), np.uint16)
    q[0, 0, :3] = 1  # |Q| = 3
    refs = np.zeros((2, h, w), np.uint16)
    # ref 0: |R| = 5760, D = 2 (pixels 0,1 differ by 1 each)    -> key 11520
    refs[0] = 1
    refs[0, 0, 0] = 2
    refs[0, 0, 1] = 2
    # ref 1: |R| = |Q| = 3, D = 3840                             -> key 11520 (tie -> 0)
    refs[1, 0, :3] = 1
    refs[1, 0, 0] = 1 + 3840
    idx, _ = count_match(q, prepare_counts(refs), masked=True, rac=True, k=2)
    np.testing.assert_array_equal(np.asarray(idx), [[0, 1]])
    refs[1, 0, 0] = 1 + 3839  # key 11517: now strictly better
    idx, _ = count_match(q, prepare_counts(refs), masked=True, rac=True, k=2)
    np.testing.assert_array_equal(np.asarray(idx), [[1, 0]])


def test_zoom_aliasing_active_reference_wins_only_without_rac():
    q = frame_with(4, value=2)
    true_ref = frame_with(4, value=2)
    true_ref.reshape(-1)[:2] = 1  # D = 2, |R| = |Q|
    alias = np.full((H, W), 2, np.uint8)  # every pixel active
    alias.reshape(-1)[0] = 1  # D = 1, |R| = 35
    refs = np.stack([alias, true_ref])
    prepared = prepare_counts(refs)
    no_rac, _ = count_match(q[None], prepared, masked=True, rac=False)
    with_rac, _ = count_match(q[None], prepared, masked=True, rac=True)
    assert int(no_rac[0]) == 0 and int(with_rac[0]) == 1


def test_no_recompilation_on_second_call():
    rng = np.random.default_rng(6)
    prepared = prepare_counts(random_counts(rng, 21), ref_chunk=8)
    count_match(random_counts(rng, 5), prepared, masked=True, rac=True, query_batch=4)
    before = count.compile_count()
    other = prepare_counts(random_counts(rng, 23), ref_chunk=8)  # same chunk count
    count_match(random_counts(rng, 7), other, masked=True, rac=True, query_batch=4)
    assert count.compile_count() == before


def test_validation_errors():
    rng = np.random.default_rng(7)
    prepared = prepare_counts(random_counts(rng, 3))
    with pytest.raises(TypeError, match="uint8 or uint16"):
        prepare_counts(random_counts(rng, 3).astype(np.float32))
    with pytest.raises(TypeError, match="uint8 or uint16"):
        count_match(random_counts(rng, 3).astype(np.int32), prepared)
    with pytest.raises(ValueError, match=r"9x4 .*7x5"):
        count_match(np.zeros((1, 4, 9), np.uint8), prepared)
    with pytest.raises(ValueError, match="empty"):
        prepare_counts(np.zeros((0, H, W), np.uint8))
    with pytest.raises(ValueError, match="k=4 exceeds"):
        count_match(random_counts(rng, 1), prepared, k=4)
    with pytest.raises(ValueError, match="power of two"):
        prepare_counts(random_counts(rng, 3), ref_chunk=3)
    with pytest.raises(ValueError, match="pixel_index"):
        prepare_counts(random_counts(rng, 3), pixel_index=[35])
    big = np.full((1, 200, 200), 65535, np.uint16)
    with pytest.raises(ValueError, match="overflow"):
        prepare_counts(big)
    prepare_counts(big, clip=10)  # clipping makes it safe


def test_empty_query_batch():
    rng = np.random.default_rng(8)
    idx, score = count_match(
        np.zeros((0, H, W), np.uint8), prepare_counts(random_counts(rng, 3)), k=2
    )
    assert idx.shape == (0, 2) and score.shape == (0, 2)


# --------------------------------------------------------------------------- pixel selection


def test_random_pixels_deterministic_distinct():
    a = random_pixels((65, 86), n_pixels=150, seed=3)
    b = random_pixels((65, 86), n_pixels=150, seed=3)
    c = random_pixels((65, 86), n_pixels=150, seed=4)
    np.testing.assert_array_equal(a.flat_index, b.flat_index)
    assert not np.array_equal(a.flat_index, c.flat_index)
    assert len(set(a.flat_index.tolist())) == 150
    assert (a.x < 86).all() and (a.y < 65).all()
    np.testing.assert_array_equal(a.y * 86 + a.x, a.flat_index)
    assert a.xy.shape == (150, 2)
    with pytest.raises(ValueError, match="exceeds"):
        random_pixels((10, 10), n_pixels=101)


def test_variance_pixels_match_numpy_with_lowest_index_ties():
    rng = np.random.default_rng(9)
    refs = random_counts(rng, 30, high=3, shape=(6, 8))
    refs[:, 2, 3] = refs[:, 0, 0]  # equal variance: flat 0 must come before flat 19
    sel = variance_pixels(refs, n_pixels=20)
    f = refs.reshape(30, -1).astype(np.int64)
    key = 30 * (f * f).sum(0) - f.sum(0) ** 2
    want = np.lexsort((np.arange(48), -key))[:20]
    np.testing.assert_array_equal(sel.flat_index, want)
    const = np.ones((5, 6, 8), np.uint8)
    np.testing.assert_array_equal(variance_pixels(const, n_pixels=7).flat_index, np.arange(7))
    with pytest.raises(ValueError, match="exceeds the 8x6 = 48"):
        variance_pixels(refs, n_pixels=49)


def pairwise_min_distance(sel, n):
    xy = sel.xy[:n].astype(float)
    d = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1))
    return d[~np.eye(n, dtype=bool)].min()


def test_mean_sampling_respects_radius_and_prefers_active_pixels():
    rng = np.random.default_rng(10)
    refs = random_counts(rng, 40, density=0.3, high=30, shape=(65, 86))
    refs[:, :, :10] = 0  # a dead band: never drawn while spaced pixels with p > 0 remain
    sel = mean_sampling_pixels(refs, n_pixels=40, seed=1)
    assert not sel.fell_back and sel.n_spaced == 40
    assert pairwise_min_distance(sel, 40) > 7
    assert (sel.x >= 10).all()
    again = mean_sampling_pixels(refs, n_pixels=40, seed=1)
    np.testing.assert_array_equal(sel.flat_index, again.flat_index)


def test_mean_sampling_suppresses_outliers():
    refs = np.zeros((10, 20, 20), np.uint8)
    refs[:, 5, 5] = 200  # hot pixel, far above mean + 2 sigma -> weight 0.01 (clip 10 still hot)
    refs[:, 15, 15] = 1
    refs[:, 15, 5] = 1
    sel = mean_sampling_pixels(refs, n_pixels=2, seed=0, outlier_value=0.0)
    assert 5 * 20 + 5 not in sel.flat_index.tolist()


def test_mean_sampling_falls_back_when_radius_makes_it_impossible():
    rng = np.random.default_rng(11)
    refs = random_counts(rng, 20, density=0.5, shape=(10, 10))
    sel = mean_sampling_pixels(refs, n_pixels=30, seed=0, exclusion_radius=7)
    assert sel.fell_back and 1 <= sel.n_spaced < 30
    assert len(set(sel.flat_index.tolist())) == 30  # still distinct
    if sel.n_spaced > 1:
        assert pairwise_min_distance(sel, sel.n_spaced) > 7
    # the spaced prefix is maximal: no remaining pixel is farther than 7 from all of it
    xy = sel.xy[: sel.n_spaced]
    ys, xs = np.divmod(np.arange(100), 10)
    far = ((xs[:, None] - xy[None, :, 0]) ** 2 + (ys[:, None] - xy[None, :, 1]) ** 2 > 49).all(1)
    assert not far.any()


def test_mean_sampling_options_scale_the_original_settings():
    from flash_jax.pixel_selection import mean_sampling_options

    opts = mean_sampling_options((86, 65), window_us=125)
    assert opts["exclusion_radius"] == pytest.approx(7 * 86 / 346)  # 1.74 px
    assert opts["outlier_value"] == pytest.approx(0.01 * 125e-6 * (346 * 260) / (86 * 65))
    full = mean_sampling_options((346, 260), window_us=1e6)
    assert full == {"exclusion_radius": 7.0, "outlier_value": 0.01}
    with pytest.raises(ValueError, match="positive"):
        mean_sampling_options((86, 65), window_us=0)


def test_mean_sampling_draws_150_spaced_pixels_on_typical_frames():
    """86x65 frames of a DAVIS346 (1 ms windows, ~0.04 events per pixel, a smooth
    activity field and 4 hot pixels): the scaled radius keeps all 150 pixels spaced,
    the unscaled 7 px cannot."""
    from flash_jax.pixel_selection import mean_sampling_options

    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:65, 0:86]
    field = 1 + np.sin(xx / 9.0) * np.cos(yy / 7.0)
    rate = 0.04 * field / field.mean()
    rate[[5, 20, 40, 60], [10, 30, 50, 80]] = 5.0  # hot pixels
    refs = rng.poisson(rate, size=(400, 65, 86)).astype(np.uint8)
    opts = mean_sampling_options((86, 65), window_us=1000)
    sel = mean_sampling_pixels(refs, n_pixels=150, seed=0, **opts)
    assert sel.n_spaced == 150 and not sel.fell_back
    d = np.hypot(*(sel.xy[:, None, :] - sel.xy[None, :, :]).transpose(2, 0, 1))
    assert d[~np.eye(150, dtype=bool)].min() > opts["exclusion_radius"]
    hot = {(10, 5), (30, 20), (50, 40), (80, 60)}
    assert len(hot & set(map(tuple, sel.xy.tolist()))) <= 1  # hot pixels rarely drawn
    unscaled = mean_sampling_pixels(refs, n_pixels=150, seed=0, exclusion_radius=7.0)
    assert unscaled.fell_back and unscaled.n_spaced < 110
