"""Correctness of the throughput harness (never timing): workload, peer agreement, outputs."""

import json

import numpy as np
import pytest

from flash_jax import bench as bm
from flash_jax.search import flash_match

faiss = pytest.importorskip("faiss")


@pytest.mark.parametrize("density", [27, 90, 170, 490], ids=lambda d: f"d{d}")
def test_generator_gives_the_requested_density(density):
    packed, counts = bm.generate_frames(3000, density, seed=3)
    assert packed.dtype == np.uint32 and packed.shape == (3000, bm.N_WORDS)
    np.testing.assert_array_equal(np.bitwise_count(packed).sum(axis=1), counts)  # exact
    lo, hi = bm.density_range(density)
    assert counts.min() >= lo and counts.max() <= hi
    assert abs(counts.mean() - density) < 0.05 * density
    # padding bits past 5,590 pixels are never set
    bits = np.unpackbits(packed.view(np.uint8), axis=1, bitorder="little")
    assert not bits[:, bm.N_PIXELS :].any()


def test_generator_is_a_deterministic_sequence():
    whole, c_whole = bm.generate_frames(bm.GEN_ROWS + 500, 90, seed=1)
    part, c_part = bm.generate_frames(1000, 90, seed=1, start=bm.GEN_ROWS - 500)
    np.testing.assert_array_equal(part, whole[bm.GEN_ROWS - 500 :])
    np.testing.assert_array_equal(c_part, c_whole[bm.GEN_ROWS - 500 :])
    other, _ = bm.generate_frames(100, 90, seed=1, stream=1)
    assert not np.array_equal(other, whole[:100])


@pytest.fixture(scope="module")
def tiny():
    refs, r_pop = bm.generate_frames(700, 27, seed=5)
    queries, q_pop = bm.generate_frames(12, 27, seed=5, stream=1)
    queries[3] = refs[123]  # an exact match
    queries[4] = 0  # an empty query: every score is 0 -> index 0
    q_pop = bm.popcounts(queries)
    return refs, r_pop, queries, q_pop


def test_reference_match_is_exact(tiny):
    refs, r_pop, queries, q_pop = tiny
    s = bm.numpy_overlaps(queries, refs)
    brute = np.bitwise_count(queries[:, None, :] & refs[None]).sum(-1)
    np.testing.assert_array_equal(s, brute)
    from fractions import Fraction

    for i in range(len(queries)):
        m = np.maximum(np.maximum(r_pop, q_pop[i]), 1)
        scores = [Fraction(int(s[i, j]), int(m[j])) for j in range(len(refs))]
        best = scores.index(max(scores))
        assert bm.reference_match(s[i : i + 1], q_pop[i : i + 1], r_pop, rac=True)[0] == best
    assert bm.reference_match(s[3:5], q_pop[3:5], r_pop, rac=True).tolist() == [123, 0]


def test_peers_agree_and_the_check_detects_disagreement(tiny):
    refs, r_pop, queries, q_pop = tiny
    options = {"query_batch": 256, "ref_chunk": 512}
    peers = bm.make_peers(options)
    states = {m: p.setup(refs) for m, p in peers.items()}
    s = bm.numpy_overlaps(queries, refs)
    expected = bm.reference_match(s, q_pop, r_pop, rac=True)
    flash = peers["flash"].run(states["flash"], queries)
    for m in ("flash", "numpy", "matmul"):
        bm.check_indices(m, peers[m].run(states[m], queries), expected)
    plain = np.asarray(flash_match(queries, refs, rac=False)[0])
    bm.check_indices("flash(rac=False)", plain, bm.reference_match(s, q_pop, r_pop, rac=False))
    ham = bm.faiss_hammings(queries, refs)
    knn_dist = peers["faiss"].run(states["faiss"], queries)[1]
    bm.check_faiss(ham, s, q_pop, r_pop, flash_plain=plain, flash_rac=flash, knn_distances=knn_dist)
    # a wrong index anywhere is detected, by every check
    wrong = flash.copy()
    wrong[7] = (wrong[7] + 1) % len(refs)
    with pytest.raises(bm.DisagreementError, match="1 of 12 queries disagree"):
        bm.check_indices("flash", wrong, expected)
    with pytest.raises(bm.DisagreementError):
        bm.check_faiss(
            ham, s, q_pop, r_pop, flash_plain=plain, flash_rac=wrong, knn_distances=knn_dist
        )
    bad_plain = plain.copy()
    bad_plain[0] = (bad_plain[0] + 1) % len(refs)
    with pytest.raises(bm.DisagreementError):
        bm.check_faiss(
            ham, s, q_pop, r_pop, flash_plain=bad_plain, flash_rac=flash, knn_distances=knn_dist
        )
    with pytest.raises(bm.DisagreementError, match="minimum Hamming"):
        bm.check_faiss(
            ham, s, q_pop, r_pop, flash_plain=plain, flash_rac=flash, knn_distances=knn_dist + 2
        )
    corrupt = ham.copy()
    corrupt[0, 0] += 2
    with pytest.raises(bm.DisagreementError, match="popcount"):
        bm.check_faiss(
            corrupt, s, q_pop, r_pop, flash_plain=plain, flash_rac=flash, knn_distances=knn_dist
        )


def test_block_merge_equals_the_whole_database(tiny):
    refs, r_pop, queries, q_pop = tiny
    expected = bm.reference_match(bm.numpy_overlaps(queries, refs), q_pop, r_pop, rac=True)
    best = None
    for lo in range(0, len(refs), 250):
        block = refs[lo : lo + 250]
        idx = bm.numpy_match(queries, block)
        s, m = bm.winner_scores(queries, block, idx)
        best = bm.merge_best(best, idx, s, m, lo)
    bm.check_indices("merged", best[0], expected)


def test_main_writes_json_markdown_png(tmp_path, capsys):
    out = tmp_path / "bench"
    # blocks of one shape (few compilations); 1200 frames are streamed as 2 x 600
    argv = ["--quick", "--sizes", "600,1200", "--batches", "1,8", "--repeats", "1",
            "--block", "600", "--bandwidth-bytes", "4e6", "--check-queries", "1",
            "--memory-sizes", "3000", "--peak-words-per-s", "2.5e10",
            "--out", str(out)]  # fmt: skip
    assert bm.main(argv) == 0
    report = json.loads((out / "throughput.json").read_text())
    assert report["peak_words_per_s"] == 2.5e10  # the user's figure; none is built in
    for key in ("environment", "bandwidth", "cache", "workload", "methods", "results",
                "scaling", "targets", "skipped", "notes", "db_read_s"):  # fmt: skip
        assert key in report
    env = report["environment"]
    assert env["backend"] and env["devices"] and env["cpu_count"] and env["jax"]
    rows = report["results"]
    assert {r["method"] for r in rows} == {"flash", "numpy", "faiss", "matmul"}
    for r in rows:
        keys = ("seconds", "n_repeats", "compile_s", "comparisons_per_s", "db_bytes_per_s",
                "bandwidth_fraction", "bytes_per_comparison", "int_ops_per_comparison",
                "rss_peak_bytes", "db_fits_l3", "x_faiss", "x_numpy", "checked_against",
        )  # fmt: skip
        for key in keys:
            assert key in r, key
        assert r["int_ops_per_comparison"] == 525 and r["density"] == 170
    streamed = [r for r in rows if r["n_ref"] == 1200]
    assert streamed and all(r["streamed_blocks"] == 2 for r in streamed)
    assert any(s["method"] == "matmul" and s["n_ref"] == 1200 for s in report["skipped"])
    memory = report["memory"]  # peak RSS of each layout's build, each in its own process
    assert [m["layout"] for m in memory] == ["dense", "transposed", "hybrid"]
    for m in memory:
        assert m["n_refs"] == 3000 and m["packed_bytes"] == 3000 * 700
        assert m["peak_rss"] >= m["db_peak_rss"] > m["packed_bytes"]
    md = (out / "throughput.md").read_text()
    assert "| method | N | B |" in md and "Streaming read measured here" in md
    assert "## Memory of building each layout" in md and "| hybrid | 3,000 |" in md
    assert (out / "throughput.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "backend=" in capsys.readouterr().out
    assert not list(out.glob(".*.tmp"))


def test_build_memory_is_the_childs_own_peak_not_the_parents():
    # the child is forked from this (large) process: its peak must not include ours
    from flash_jax.bench.memory import build_peak_rss

    ballast = np.ones(1 << 30, np.uint8)  # 1 GiB resident in the parent
    ballast[::4096] = 2
    with open("/proc/self/status") as f:
        parent = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmRSS:"))
    row = build_peak_rss(2000, "dense", density=27)
    assert row["peak_rss"] >= row["db_peak_rss"] > row["packed_bytes"]
    # a fresh interpreter with jax holds far less than this test process plus the ballast
    assert row["db_peak_rss"] < parent - ballast.nbytes // 2
    del ballast
