"""The distributed index over 2 and 3 local CPU processes (gloo), against one process.

Every process of a run executes :data:`WORKER`: it builds its part of each
case's database with :class:`flash_jax.search.distributed.DistributedIndex`
and searches; every rank writes its answers, and the test compares them with
the independent Fraction reference of ``tests/reference.py`` (exact
integers, float32 scores computed from the reference's ``S``, ``M``, ``|Q|``).
Each process imports JAX (seconds on a loaded machine), so the runs are few,
the databases tiny, and every run has a timeout.
"""

import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from reference import reference_match

from flash_jax.search import check_query_frame_size, distributed
from flash_jax.search.distributed import DistributedError, DistributedIndex

FRAME = (16, 12)  # 192 pixels, 6 words
N_WORDS = 6
RUN_TIMEOUT_S = 240

# One run: every case below, searched by every process; rank r writes out_r.npz.
WORKER = r"""
import json, sys
import numpy as np
from flash_jax.search import distributed as dist
rank, n_proc = dist.initialize(timeout_s=60)
import jax
jax.config.update("jax_numpy_dtype_promotion", "strict")
from flash_jax.search.distributed import DistributedIndex
folder = sys.argv[1]
data = np.load(f"{folder}/input.npz")
cases = json.loads(open(f"{folder}/cases.json").read())
out = {}
for c in cases:
    refs, queries = data[c["refs"]], data[c["queries"]]
    bounds = np.concatenate([[0], np.cumsum(c["sizes"][str(n_proc)])])
    a, b = int(bounds[rank]), int(bounds[rank + 1])
    index = DistributedIndex.build(refs[a:b], offset=a, frame_size=(16, 12), layout=c["layout"])
    idx, score = index.search(queries, k=c["k"], rac=c["rac"])
    out[c["name"] + "/idx"], out[c["name"] + "/score"] = np.asarray(idx), np.asarray(score)
    out[c["name"] + "/sizes"] = np.asarray(index.sizes)
    if c.get("take"):
        times = np.arange(a, b, dtype=np.float64) * 0.1 + 1e-9
        out[c["name"] + "/take"] = index.take(times, np.asarray(idx).reshape(-1))
# a bad argument on one process, different queries on another: every process raises
refs, queries = data["refs"], data["queries"]
for label, kwargs in (
    ("bad_k", {"k": 0 if rank == 1 else 1}),
    ("other_queries", {"k": 1, "queries": queries[::-1] if rank == 0 else queries}),
):
    q = kwargs.pop("queries", queries)
    try:
        index.search(q, **kwargs)
        out["error/" + label] = np.array("none")
    except ValueError as err:
        out["error/" + label] = np.array(str(err))
np.savez(f"{folder}/out_{rank}.npz", **out)
"""


def _frames(rng, n, density):
    bits = rng.random((n, N_WORDS * 32)) < density
    bits[:, FRAME[0] * FRAME[1] :] = False
    return np.packbits(bits, axis=1, bitorder="little").view("<u4").astype(np.uint32)


def _pixels(active):
    bits = np.zeros(N_WORDS * 32, bool)
    bits[active] = True
    return np.packbits(bits, bitorder="little").view("<u4").astype(np.uint32)


def _inputs():
    """Tiny databases with ties placed across every process boundary of the cases."""
    rng = np.random.default_rng(23)
    refs = _frames(rng, 41, 0.15)
    queries = _frames(rng, 9, 0.15)
    # exact duplicates of reference 3 in every part: ties go to the lowest global index
    for j in (13, 20, 27, 39):
        refs[j] = refs[3]
    queries[0] = refs[3]
    queries[1] = 0  # an empty query: index 0, score 0
    # equal RAC scores with different (S, M): Q has 10 pixels; reference 8 has 10 pixels,
    # 5 of them Q's (5/10); reference 33 has 20, all 10 of Q's among them (10/20)
    pixels = lambda *ranges: _pixels([p for r in ranges for p in range(*r)])  # noqa: E731
    queries[2] = pixels((0, 10))
    refs[8] = pixels((0, 5), (150, 155))
    refs[33] = pixels((0, 10), (100, 110))
    return {"refs": refs, "queries": queries, "none": queries[:0]}


# sizes per process count: even, uneven (a part smaller than k), with empty parts; each
# (layout, k, rac) compiles its kernels once per process, so the cases are few
CASES = [
    {"name": "dense_top1_rac", "layout": "dense", "k": None, "rac": True, "take": True,
     "sizes": {"2": [21, 20], "3": [14, 14, 13]}},
    {"name": "dense_top3_norac_uneven", "layout": "dense", "k": 3, "rac": False,
     "sizes": {"2": [2, 39], "3": [13, 1, 27]}},
    {"name": "transposed_top1_rac_uneven", "layout": "transposed", "k": None, "rac": True,
     "sizes": {"2": [36, 5], "3": [20, 8, 13]}},
    {"name": "transposed_top4_norac_empty_part", "layout": "transposed", "k": 4, "rac": False,
     "sizes": {"2": [0, 41], "3": [20, 0, 21]}},
    {"name": "empty_queries", "layout": "dense", "k": 3, "rac": False, "queries": "none",
     "sizes": {"2": [20, 21], "3": [10, 10, 21]}},
]  # fmt: skip


def _expected(data, case):
    queries = data[case.get("queries", "queries")]
    k = case["k"] or 1
    if len(queries) == 0:
        shape = (0,) if case["k"] is None else (0, k)
        return np.zeros(shape, np.int32), np.zeros(shape, np.float32)
    idx, s, m, q_pop = reference_match(queries, data["refs"], rac=case["rac"], k=k)
    score = s.astype(np.float32)
    if case["rac"]:
        score = q_pop.astype(np.float32)[:, None] * score / m.astype(np.float32)
    if case["k"] is None:
        return idx[:, 0].astype(np.int32), score[:, 0]
    return idx.astype(np.int32), score


def _run(tmp_path, n_proc):
    data = _inputs()
    for case in CASES:
        case.setdefault("refs", "refs")
        case.setdefault("queries", "queries")
    np.savez(tmp_path / "input.npz", **data)
    (tmp_path / "cases.json").write_text(json.dumps(CASES))
    result = distributed.launch_local(
        [sys.executable, "-c", WORKER, str(tmp_path)], n_proc, timeout_s=RUN_TIMEOUT_S
    )
    assert result.ok, result.stderr[result.failed or 0][-3000:]
    return data, [dict(np.load(tmp_path / f"out_{r}.npz")) for r in range(n_proc)]


@pytest.mark.parametrize("n_proc", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_processes_equal_one_process(tmp_path, n_proc):
    data, outs = _run(tmp_path, n_proc)
    # the tie cases really are ties across the parts' boundaries
    tied = reference_match(data["queries"][:1], data["refs"], rac=True, k=5)[0][0]
    assert tied.tolist() == [3, 13, 20, 27, 39]
    for rac, best in ((True, [8, 33]), (False, [33, 8])):
        got = reference_match(data["queries"][2:3], data["refs"], rac=rac, k=2)[0][0]
        assert got.tolist() == best
    for rank, out in enumerate(outs):
        bad_k, other = str(out["error/bad_k"]), str(out["error/other_queries"])
        if rank == 1:
            assert "k must be a positive integer" in bad_k, bad_k
        else:
            assert "process(es) [1] failed" in bad_k, bad_k
        assert "disagree on query bytes" in other, other
    for case in CASES:
        want_idx, want_score = _expected(data, case)
        name = case["name"]
        for rank, out in enumerate(outs):
            assert out[f"{name}/sizes"].tolist() == case["sizes"][str(n_proc)], (name, rank)
            np.testing.assert_array_equal(out[f"{name}/idx"], want_idx, err_msg=f"{name} {rank}")
            assert out[f"{name}/idx"].dtype == np.int32
            # bit for bit: float32 scores compared as integers
            np.testing.assert_array_equal(
                out[f"{name}/score"].view(np.int32), want_score.view(np.int32), err_msg=name
            )
            if case.get("take"):
                want_times = want_idx.astype(np.float64) * 0.1 + 1e-9
                np.testing.assert_array_equal(out[f"{name}/take"], want_times)


KILLED = r"""
import os, sys, time
from flash_jax.search import distributed as dist
rank, n = dist.initialize(timeout_s=10)
import numpy as np
from flash_jax.search.distributed import DistributedIndex
refs = np.arange(1, 1 + 20 * 6, dtype=np.uint32).reshape(20, 6)
part = dist.process_slice(20)
index = DistributedIndex.build(refs[part], offset=part.start)
if rank == 1:
    os._exit(9)  # dies between two collectives
time.sleep(1)
try:
    index.search(refs[:3])
except dist.DistributedError as err:
    print("CLEAR ERROR:", err, file=sys.stderr, flush=True)
    os._exit(3)
print("no error", file=sys.stderr)
"""


def test_killed_process_gives_a_clear_error_on_the_others(tmp_path):
    # run the processes by hand (launch_local would stop rank 0 as soon as rank 1 dies)
    port = distributed.free_port()
    t0 = time.monotonic()
    procs = []
    for rank in range(2):
        env = {**_env(), "JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}",
               "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": str(rank)}  # fmt: skip
        procs.append(
            subprocess.Popen(
                [sys.executable, "-c", KILLED], env=env, stderr=subprocess.PIPE, text=True
            )
        )
    try:
        errs = [p.communicate(timeout=RUN_TIMEOUT_S)[1] for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert procs[1].returncode == 9
    # rank 0 either raises DistributedError (its gather lost the peer) or is stopped by
    # the runtime's heartbeat; either way it ends, non-zero, and says why
    assert procs[0].returncode != 0
    assert "CLEAR ERROR:" in errs[0] or "another task died" in errs[0], errs[0][-2000:]
    assert "no error" not in errs[0]
    assert time.monotonic() - t0 < RUN_TIMEOUT_S


def _env():
    import os

    return dict(os.environ)


def _closed_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens there once closed


def test_unreachable_coordinator_is_a_clear_error_within_the_timeout():
    code = (
        "from flash_jax.search import distributed as d\n"
        "try:\n"
        "    d.initialize(timeout_s=3)\n"
        "except d.DistributedError as err:\n"
        "    print('CLEAR ERROR:', err)\n"
    )
    env = {**_env(), "JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{_closed_port()}",
           "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}  # fmt: skip
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert "CLEAR ERROR:" in done.stdout, done.stderr[-2000:]
    assert "cannot reach the coordinator" in done.stdout and "within 3 s" in done.stdout
    assert time.monotonic() - t0 < 60


def test_coordinator_address_of_another_machine_is_refused_on_process_0():
    # 192.0.2.1 (TEST-NET-1) is never an address of this machine
    with pytest.raises(DistributedError, match="not an address of this machine"):
        distributed.initialize("192.0.2.1:1234", 2, 0, timeout_s=3)


@pytest.mark.parametrize(
    "args, match",
    [
        (("localhost", 2, 0), "HOST:PORT"),
        (("localhost:99999", 2, 0), "HOST:PORT"),
        (("localhost:1234", 2, 2), r"process_id must be an int in \[0, 2\)"),
        (("localhost:1234", 0, 0), "num_processes must be a positive integer"),
        (("localhost:1234", None, 0), "JAX_NUM_PROCESSES"),
    ],
)
def test_initialize_refuses_bad_arguments(monkeypatch, args, match):
    monkeypatch.delenv("JAX_NUM_PROCESSES", raising=False)
    monkeypatch.delenv("JAX_PROCESS_ID", raising=False)
    with pytest.raises(ValueError, match=match):
        distributed.initialize(*args, timeout_s=3)


def test_initialize_names_a_bad_environment_value(monkeypatch):
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='two' is not an integer"):
        distributed.initialize("localhost:1234", timeout_s=3)


# ------------------------------------------------------------------ one process, in the test


@pytest.mark.parametrize(
    "n, p, want",
    [(10, 3, [(0, 4), (4, 8), (8, 10)]), (2, 3, [(0, 1), (1, 2), (2, 2)]), (0, 2, [(0, 0)] * 2)],
)
def test_process_slice_tiles_the_database(n, p, want):
    got = [distributed.process_slice(n, process_id=r, n_processes=p) for r in range(p)]
    assert [(s.start, s.stop) for s in got] == want


def test_process_slice_refuses_a_rank_outside_the_run():
    with pytest.raises(ValueError, match=r"process_id must be an int in \[0, 2\)"):
        distributed.process_slice(10, process_id=2, n_processes=2)


def test_single_process_index_checks_its_part_and_its_queries():
    rng = np.random.default_rng(0)
    refs = _frames(rng, 12, 0.2)
    with pytest.raises(ValueError, match=r"parts \[3, 15\) do not tile"):
        DistributedIndex.build(refs, offset=3)
    with pytest.raises(ValueError, match="empty"):
        DistributedIndex.build(refs[:0], offset=0)
    index = DistributedIndex.build(refs, offset=0, frame_size=FRAME)
    assert (index.n_refs, index.offsets, index.sizes, index.n_processes) == (12, (0,), (12,), 1)
    with pytest.raises(ValueError, match="k=13 exceeds the database size 12"):
        index.search(refs[:2], k=13)
    with pytest.raises(TypeError, match="uint32"):
        index.search(refs[:2].astype(np.int32))
    with pytest.raises(ValueError, match="query frames are 12x16"):
        check_query_frame_size(index, (12, 16))
    with pytest.raises(ValueError, match="6 rows"):
        DistributedIndex.build(refs[:6], offset=0).take(np.zeros(5), [0])
    # one process: the same answer as the reference
    idx, score = index.search(refs[:4], k=2, rac=True)
    want = reference_match(refs[:4], refs, rac=True, k=2)[0]
    np.testing.assert_array_equal(np.asarray(idx), want)


def test_launch_local_stops_the_others_when_one_fails():
    code = (
        "import os, sys, time\n"
        "if os.environ['JAX_PROCESS_ID'] == '1':\n"
        "    sys.exit(5)\n"
        "time.sleep(60)\n"
    )
    t0 = time.monotonic()
    result = distributed.launch_local([sys.executable, "-c", code], 3, timeout_s=50, grace_s=2)
    assert result.failed == 1 and not result.ok and not result.timed_out
    assert result.returncodes[1] == 5
    assert result.returncodes[0] != 0 and result.returncodes[2] != 0  # stopped, not waited for
    assert time.monotonic() - t0 < 30


# ------------------------------------------------------------------ the command line


def _cli_database(tmp_path):
    """The 7-window clip of test_cli, indexed, with 2-D positions (exact float64 values)."""
    from test_cli import EVENTS, SENSOR

    from flash_jax import ReferenceDatabase
    from flash_jax.readers import save_events

    events = tmp_path / "events.h5"
    save_events(events, EVENTS, sensor_size=SENSOR)
    db = ReferenceDatabase.from_events(EVENTS, "0.25ms", sensor_size=SENSOR, frame_size=(16, 8))
    n = len(db)
    positions = np.stack([np.arange(n) * 1.1, np.arange(n) / 3.0], axis=1)
    db = ReferenceDatabase(
        packed=db.packed,
        popcounts=db.popcounts,
        times_us=db.times_us,
        config=db.config,
        positions=positions,
        position_kind="metres",
    )
    db.save(tmp_path / "db.h5")
    return tmp_path / "db.h5", events


def _flash_vpr(*argv):
    return subprocess.run(
        [sys.executable, "-m", "flash_jax.cli", *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S,
    )


def test_query_with_processes_writes_the_single_process_matches(tmp_path):
    db, events = _cli_database(tmp_path)
    one, three = tmp_path / "one.csv", tmp_path / "three.csv"
    done = _flash_vpr("query", db, events, "--out", one)
    assert done.returncode == 0, done.stderr
    # 7 references over 3 processes: parts of 3, 3 and 1; winners on every part
    done = _flash_vpr("query", db, events, "--out", three, "--processes", 3, "--timeout", 60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines() == [
        f"matched 7 query windows against 7 references (3 processes) -> {three}"
    ]
    assert three.read_text() == one.read_text()  # the same CSV, byte for byte
    matches = [int(line.split(",")[2]) for line in one.read_text().splitlines()[1:]]
    assert set(matches) & {0, 1, 2} and set(matches) & {3, 4, 5} and 6 in matches


def test_query_with_processes_fails_in_one_line_and_writes_nothing(tmp_path):
    db, _ = _cli_database(tmp_path)
    out = tmp_path / "m.csv"
    done = _flash_vpr("query", db, tmp_path / "missing.h5", "--out", out, "--processes", 2)
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flash-vpr: error: process "), done.stderr
    assert "of 2 failed first" in lines[0] and "missing.h5" in lines[0]
    assert not out.exists()


def test_localizer_searches_a_distributed_index():
    import flash_jax as fj

    config = fj.FrameConfig(sensor_size=(32, 24), frame_size=FRAME, window_us=1000)
    rng = np.random.default_rng(8)
    refs = _frames(rng, 30, 0.1)
    n = 600
    t = np.sort(rng.integers(0, 20_000, n))
    ev = fj.make_events(
        t, rng.integers(0, 32, n), rng.integers(0, 24, n), np.ones(n), sensor_size=(32, 24)
    )
    index = DistributedIndex.build(refs, offset=0, frame_size=FRAME)  # one process
    loc = fj.Localizer(index, frame_config=config, k=2, keep_frames=True)
    ests = [e for e in loc.push(ev[:250]) + loc.push(ev[250:]) + loc.flush() if not e.empty]
    assert len(ests) > 10
    frames = np.stack([e.frame for e in ests])
    want = reference_match(frames, refs, rac=True, k=2)[0]
    assert np.array_equal(np.array([e.indices for e in ests]), want)
    assert len(set(want[:, 0].tolist())) > 3


def test_query_distributed_without_an_environment_says_what_to_set(tmp_path, monkeypatch):
    db, events = _cli_database(tmp_path)
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(name, raising=False)
    done = _flash_vpr("query", db, events, "--out", tmp_path / "m.csv", "--distributed")
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no distributed environment found" in lines[0], done.stderr
    assert "JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID" in lines[0]
    assert not (tmp_path / "m.csv").exists()
