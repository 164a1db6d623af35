"""Ctrl-C and SIGTERM during ``flash-vpr index``: exit 130 / 143, the previous output untouched.

The signals are real (``os.kill``), sent by the child process to itself at chosen
points of the command (so every point is hit deterministically) or by this process
from outside while the child writes its temporary file. The "swallowed" points send
the signal from inside a ``__del__``, where Python prints "Exception ignored" and drops
the KeyboardInterrupt -- what happened when the interrupt landed in a JAX
garbage-collection callback: the command must stop anyway.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flash_jax import make_events, save_events

REPO = Path(__file__).resolve().parent.parent

CHILD = r"""
import gc, json, os, signal, sys, time
import h5py
import flash_jax.cli as cli
import flash_jax.database as database

events, folder, points = sys.argv[1], sys.argv[2], sys.argv[3].split(",")

class SignalInDel:
    def __init__(self, sig):
        self.sig = sig
    def __del__(self):
        os.kill(os.getpid(), self.sig)

def fire(how):
    sig = signal.SIGTERM if how.startswith("term") else signal.SIGINT
    if how.endswith("swallowed"):
        obj = SignalInDel(sig)
        del obj  # the handler's exception is raised in __del__ and dropped
        gc.collect()
    elif how == "none":
        return
    elif how.endswith("sleep"):
        time.sleep(3)  # an external signal arrives here
    else:
        os.kill(os.getpid(), sig)
        for _ in range(1000):  # the handler runs between bytecodes
            pass

def hook(module, name, how):
    original = getattr(module, name)
    fired = []
    def wrapper(*args, **kwargs):
        if not fired:  # one signal per run, at the first call
            fired.append(True)
            fire(how)
        return original(*args, **kwargs)
    setattr(module, name, wrapper)
    return original

targets = {"load": (cli, "_load"), "frames": (database, "packed_frames"),
           "write": (h5py.Group, "create_dataset")}
results = {}
for point in points:
    where, how = point.split(":")
    module, name = targets[where]
    original = hook(module, name, how)
    out = os.path.join(folder, f"{where}-{how}.h5")
    argv = ["index", events, "--window", "1ms", "--frame-size", "16x8", "--out", out]
    try:
        rc = cli.main(argv)
    finally:
        setattr(module, name, original)
    results[point] = rc
    print(json.dumps({"point": point, "rc": rc}), flush=True)
"""


@pytest.fixture(scope="module")
def events_file(tmp_path_factory):
    rng = np.random.default_rng(0)
    n = 20_000
    ev = make_events(
        np.sort(rng.integers(0, 200_000, n)),
        rng.integers(0, 32, n),
        rng.integers(0, 16, n),
        rng.integers(0, 2, n),
        sensor_size=(32, 16),
    )
    path = tmp_path_factory.mktemp("ev") / "events.h5"
    save_events(path, ev, sensor_size=(32, 16))
    return path


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["JAX_PLATFORMS"] = "cpu"
    return env


POINTS = {
    "load:int": 130,
    "frames:int": 130,
    "frames:swallowed": 130,
    "write:int": 130,
    "write:swallowed": 130,
    "write:term": 143,
    "write:termswallowed": 143,
}


def test_interrupts_at_every_point_stop_with_130_and_keep_the_output(tmp_path, events_file):
    for point in POINTS:
        (tmp_path / f"{point.replace(':', '-')}.h5").write_bytes(b"previous")
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(events_file), str(tmp_path), ",".join(POINTS)],
        capture_output=True,
        text=True,
        timeout=300,
        env=_env(),
    )
    assert proc.returncode == 0, proc.stderr
    got = {r["point"]: r["rc"] for r in map(json.loads, proc.stdout.splitlines())}
    assert got == POINTS, proc.stderr
    for point in POINTS:
        assert (tmp_path / f"{point.replace(':', '-')}.h5").read_bytes() == b"previous", point
    assert sorted(os.listdir(tmp_path)) == sorted(f"{p.replace(':', '-')}.h5" for p in POINTS)
    lines = proc.stderr.splitlines()
    assert lines.count("flash-vpr: interrupted") == len(POINTS)
    # the one sent in the framing really was swallowed where it landed; those sent in the
    # HDF5 write were held (atomic_hdf5: no exception is raised there) and raised after it
    assert proc.stderr.count("Exception ignored in: <function SignalInDel.__del__") == 1


def test_the_hooks_alone_change_nothing(tmp_path, events_file):
    # the same child with a hook that sends no signal builds the database: exit 0
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(events_file), str(tmp_path), "write:none"],
        capture_output=True,
        text=True,
        timeout=300,
        env=_env(),
    )
    assert json.loads(proc.stdout.splitlines()[-1])["rc"] == 0, proc.stderr
    assert sorted(os.listdir(tmp_path)) == ["write-none.h5"]


def _wait_for_temp(folder: Path, proc, timeout=120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if any(".flash_jax-" in p.name for p in folder.iterdir()):
            return
        if proc.poll() is not None:
            raise AssertionError(f"child ended first: {proc.communicate()}")
        time.sleep(0.02)
    raise AssertionError("no temporary file appeared")


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_an_external_signal_during_the_write_keeps_the_output(tmp_path, events_file, sig, code):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    db = out_dir / "write-sleep.h5"
    db.write_bytes(b"previous")
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(events_file), str(out_dir), "write:sleep"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    try:
        _wait_for_temp(out_dir, proc)  # the child sleeps 3 s inside the HDF5 write
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert json.loads(stdout.splitlines()[-1])["rc"] == code, stderr
    assert "flash-vpr: interrupted" in stderr
    assert db.read_bytes() == b"previous"
    assert os.listdir(out_dir) == ["write-sleep.h5"]  # the temporary file is gone


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads /proc (Linux)")
def test_twenty_sigints_at_random_times_are_never_lost(tmp_path, events_file):
    # before flash_jax.import_signals, a Ctrl-C while flash_jax was imported landed in JAX's
    # gc callback ('Exception ignored in _xla_gc_callback') and the command ran on: exit 0,
    # output replaced.
    # Two commands at a time (each pays JAX's import): ~30 s on 2 quiet cores, minutes on a
    # loaded machine. The longer version: experiments/interrupt_fuzz.py.
    import random

    sys.path.insert(0, str(REPO / "experiments"))
    import interrupt_fuzz

    outs = [tmp_path / "a" / "db.h5", tmp_path / "b" / "db.h5"]
    for out in outs:
        out.parent.mkdir()
    proc, ready = interrupt_fuzz.start(events_file, outs[0])  # one run to its end
    stdout, stderr = proc.communicate(timeout=120)
    span = time.monotonic() - ready
    assert proc.returncode == 0, stderr
    complete = outs[0].read_bytes()
    rng = random.Random(20)
    outcomes = []
    for _ in range(10):
        runs = []
        for out in outs:
            out.write_bytes(b"previous")
            proc, ready = interrupt_fuzz.start(events_file, out)
            runs.append((ready + rng.uniform(0, span), proc, out))
        for when, proc, _ in sorted(runs, key=lambda r: r[0]):
            time.sleep(max(0.0, when - time.monotonic()))
            proc.send_signal(signal.SIGINT)
        for _, proc, out in runs:
            stdout, stderr = proc.communicate(timeout=120)
            outcomes.append(interrupt_fuzz.classify(proc.returncode, stdout, stderr, out, complete))
    # every run: stopped (130, the one line, the previous output, no temporary file) or the
    # signal came once the work was committed (the complete new output)
    assert set(outcomes) <= {"stopped", "after commit"}, outcomes
    assert outcomes.count("stopped") >= 10, outcomes  # most land while the command works
