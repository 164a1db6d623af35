"""flash_jax.hybrid: both layouts agree with an independent reference; the rule's choices."""

import dataclasses
import functools

import jax
import numpy as np
import pytest
from reference import reference_match, reference_top1

import flash_jax as fj
from flash_jax.bits import pack_frames
from flash_jax.search import CostModel, DenseIndex, Rates, TransposedIndex, choice, transposed
from flash_jax.search import dense as dense_module
from flash_jax.search.choice import measure_rates

SHAPE = (45, 86)  # (H, W): 3,870 px, 121 words
FRAME_SIZE = (86, 45)
# a cost model with fixed coefficients (the development machine's, seconds per reference),
# so that the choices below do not depend on this machine's calibration
MODEL = CostModel(
    dense_query=32e-9,
    dense_batch=97e-9,
    dense_batch_query=6e-9,
    transposed_query=0.1e-9,
    transposed_row=0.0107e-9,
    transposed_wide_query=1.55e-9,
    transposed_wide_row=0.0159e-9,
    host_recount=0.1e-6,
    device_pass=500e-6,
)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    refs = pack_frames(rng.random((700, *SHAPE)) < 0.01)
    sparse = pack_frames(rng.random((5, *SHAPE)) < 0.005)
    dense = pack_frames(rng.random((20, *SHAPE)) < 0.3)
    return refs, sparse, dense, fj.HybridIndex.build(refs, frame_size=FRAME_SIZE, cost_model=MODEL)


@pytest.mark.parametrize("layout", ["auto", "dense", "transposed"])
@pytest.mark.parametrize("rac", [True, False], ids=["rac", "norac"])
def test_every_layout_gives_the_reference_answer(data, layout, rac):
    refs, sparse, dense, index = data
    queries = np.concatenate([sparse, dense[:3], refs[[9]]])
    chosen = dataclasses.replace(index, layout=layout, query_batch=4)
    idx, score = chosen.search(queries, rac=rac)
    np.testing.assert_array_equal(np.asarray(idx), reference_top1(queries, refs, rac=rac)[0])
    want_idx, want_score = fj.flash_match(queries, refs, rac=rac)
    np.testing.assert_array_equal(np.asarray(idx), np.asarray(want_idx))
    np.testing.assert_array_equal(np.asarray(score), np.asarray(want_score))


def test_auto_uses_the_rule_per_batch(data, monkeypatch):
    refs, sparse, dense, index = data
    calls = []
    real_t, real_d = TransposedIndex.search, DenseIndex.search
    monkeypatch.setattr(
        TransposedIndex, "search", lambda *a, **k: calls.append("t") or real_t(*a, **k)
    )
    monkeypatch.setattr(DenseIndex, "search", lambda *a, **k: calls.append("d") or real_d(*a, **k))
    queries = np.concatenate([sparse, dense])  # batches of 5: sparse, then 4 of dense queries
    by5 = dataclasses.replace(index, query_batch=5)
    by5.search(queries)
    active = np.bitwise_count(queries).sum(1)
    want = [
        "t" if fj.prefer_transposed(5, active[i : i + 5], model=MODEL) else "d"
        for i in range(0, 25, 5)
    ]
    assert calls == want
    assert calls == ["t", "d", "d", "d", "d"]  # the data exercise both branches
    layouts = ["transposed", "dense", "dense", "dense", "dense"]
    assert by5.plan(queries) == [
        (i, i + 5, chosen) for i, chosen in zip(range(0, 25, 5), layouts, strict=True)
    ]
    assert by5.plan(queries[:7]) == [(0, 5, "transposed"), (5, 7, "dense")]
    assert index.plan(sparse, k=2) == [(0, 5, "dense")]  # top-k: the dense kernel
    calls.clear()
    idx, _ = index.search(sparse, k=2)  # auto sends top-k to the dense kernel
    assert calls == ["d"]
    t_idx, _ = dataclasses.replace(index, layout="transposed").search(sparse, k=2)  # host top-k
    assert calls == ["d", "t"]
    want = reference_match(sparse, refs, rac=True, k=2)[0]
    np.testing.assert_array_equal(np.asarray(idx), want)
    np.testing.assert_array_equal(np.asarray(t_idx), want)


def test_prefer_transposed_follows_the_cost_model():
    # the documented model, written out here independently of choice.py
    m = MODEL

    def transposed_cost(rows):
        if rows <= 240:
            return m.transposed_query + m.transposed_row * rows
        return m.transposed_wide_query + m.transposed_wide_row * rows

    def dense_cost(b):
        return m.dense_query * b if b < 8 else m.dense_batch + m.dense_batch_query * b

    buckets = {3: 15, 27: 30, 60: 60, 90: 90, 170: 180, 300: 480, 500: 960, 2000: 3840}
    for b in (1, 4, 16, 64):
        for k, rows in buckets.items():
            assert transposed.bucket(k) == rows
            want = b * transposed_cost(rows) < dense_cost(b)
            assert fj.prefer_transposed(b, k, model=MODEL) == want, (b, k)
    # the measured winners on the development machine (experiments/results/transposed)
    prefer = functools.partial(fj.prefer_transposed, model=MODEL)
    assert prefer(1, 27) and prefer(1, 500)
    assert prefer(64, 170) and not prefer(64, 300)
    assert prefer(16, 300) and not prefer(16, 500)
    mixed = [5, 200, 1000]  # per-query active pixels: the costs add up
    want = transposed_cost(15) + transposed_cost(240) + transposed_cost(1920) < dense_cost(3)
    assert prefer(3, mixed) == want
    with pytest.raises(ValueError, match="n_queries"):
        prefer(0, 5)
    with pytest.raises(ValueError, match="active_pixels"):
        prefer(2, [-1, 3])
    with pytest.raises(ValueError, match="one per query"):
        prefer(3, [5, 6])
    with pytest.raises(TypeError, match="integers"):
        prefer(1, 2.5)
    with pytest.raises(TypeError, match="CostModel"):
        fj.prefer_transposed(1, 5, model="fast")
    with pytest.raises(ValueError, match="dense_query"):
        CostModel(**{**dataclasses.asdict(MODEL), "dense_query": -1.0})


def test_calibrated_model_is_measured_here():
    # the calibration times its programs here: finite rates > 0, and a bucket of 960
    # rows costs more than one of 30 on any backend
    rates = measure_rates()
    assert rates.backend == "cpu"
    for name, value in dataclasses.asdict(rates).items():
        if name != "backend":
            assert np.isfinite(value) and value > 0, name
    model = CostModel.calibrate(n_words=121)
    assert model.backend == "cpu" and model.dense_query > 0 and model.host_recount > 0
    assert model.transposed_cost(960) > model.transposed_cost(30)
    with pytest.raises(ValueError, match="n_words"):
        CostModel.calibrate(n_words=0)


def test_rates_extrapolate_by_the_bytes_model():
    # the documented bytes model, written out here independently of choice.py
    rates = Rates(
        stream_word=3e-10,
        loop_word=7e-10,
        lane_word=8e-10,
        program_call=4e-4,
        host_recount=8e-8,
        backend="cpu",
    )
    for n_words in (1, 121, 175):
        m = rates.model(n_words=n_words)
        assert m.dense_query == pytest.approx(n_words * 3e-10)
        assert m.dense_batch == pytest.approx(n_words * 3e-10)  # one pass over the database
        assert m.dense_batch_query == pytest.approx(n_words * 8e-10 / 16)  # 16 queries a lane
        assert m.transposed_row == pytest.approx(3e-10 / 32)  # one bit per reference and row
        assert m.transposed_wide_row == pytest.approx(7e-10 / 32)
        assert m.transposed_query == m.transposed_wide_query == pytest.approx(3 / 4 * 3e-10)
        assert (m.host_recount, m.device_pass, m.backend) == (8e-8, 4e-4, "cpu")
    # the per-reference model does not depend on the database size, only on its words
    assert rates.model(n_words=350).dense_cost(64) == pytest.approx(
        2 * rates.model(n_words=175).dense_cost(64)
    )
    with pytest.raises(ValueError, match="n_words"):
        rates.model(n_words=0)


def test_measured_model_is_cached_per_backend(monkeypatch):
    fixed = Rates(3e-10, 7e-10, 8e-10, 4e-4, 8e-8, "cpu")
    calls = []
    monkeypatch.setattr(choice, "measure_rates", lambda: calls.append(1) or fixed)
    monkeypatch.setattr(jax, "default_backend", lambda: "backend-of-this-test")
    a = fj.search.measured_model(n_words=121)
    b = fj.search.measured_model(n_words=175)
    assert len(calls) == 1  # one measurement per backend, a model per word count
    assert a == fixed.model(n_words=121) and b == fixed.model(n_words=175)
    assert fj.search.measured_model(n_words=121) == a and len(calls) == 1


def test_threads_that_need_the_model_at_once_share_one_measurement(monkeypatch):
    import threading
    import time

    fixed = Rates(3e-10, 7e-10, 8e-10, 4e-4, 8e-8, "cpu")
    calls = []

    def slow():
        calls.append(1)
        time.sleep(0.2)  # long enough for every thread to ask while it runs
        return fixed

    monkeypatch.setattr(choice, "measure_rates", slow)
    monkeypatch.setattr(jax, "default_backend", lambda: "backend-of-the-thread-test")
    start = threading.Barrier(4)
    models = []

    def ask():
        start.wait()
        models.append(fj.search.measured_model(n_words=175))

    threads = [threading.Thread(target=ask) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(calls) == 1 and models == [fixed.model(n_words=175)] * 4


def test_model_of_an_index_is_the_measured_one_and_compiles_none_of_it(data):
    refs, sparse, _, _ = data
    index = fj.HybridIndex.build(refs, frame_size=FRAME_SIZE)  # no cost_model given
    before = dense_module.compile_count()
    model = index.model()
    assert model == fj.search.measured_model(n_words=index.n_words)
    assert dense_module.compile_count() == before  # nothing of the index was compiled
    given = fj.HybridIndex(dense=index.dense, transposed=index.transposed, cost_model=MODEL)
    assert given.model() is MODEL


def test_bad_input(data):
    refs, sparse, _, index = data
    with pytest.raises(ValueError, match="layout"):
        dataclasses.replace(index, layout="fastest")
    with pytest.raises(ValueError, match="query_batch"):
        dataclasses.replace(index, query_batch=0)
    with pytest.raises(ValueError, match="different frame sizes"):
        index.search(sparse[:, :100])
    with pytest.raises(TypeError, match="uint32"):
        index.search(sparse.astype(np.int32))
    idx, score = index.search(sparse[:0])
    assert idx.shape == (0,) and score.shape == (0,)
    with pytest.raises(ValueError, match="query_batch"):
        fj.HybridIndex.build(refs, query_batch=0)
    with pytest.raises(TypeError, match="uint32"):
        index.plan(sparse.astype(np.float64))
    with pytest.raises(ValueError, match="words"):
        index.plan(sparse[:, :100])
    other = fj.build_transposed_index(refs[:-1], frame_size=FRAME_SIZE)
    with pytest.raises(ValueError, match="different databases"):
        fj.HybridIndex(dense=index.dense, transposed=other)
    with pytest.raises(TypeError, match="DenseIndex"):
        fj.HybridIndex(dense=refs, transposed=index.transposed)
