"""flash_jax.atomic: atomic writes, stale temporary files, interrupts that cannot be lost."""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import subprocess
import sys

import pytest

from flash_jax.atomic import (
    Interrupted,
    atomic_hdf5,
    atomic_path,
    check_interrupted,
    interrupt_guard,
)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid  # reaped: no process has this pid now (barring reuse within ms)


@pytest.mark.parametrize("bad", ["", " ", ".", "..", "sub/"])
def test_empty_or_folder_paths_are_refused(tmp_path, monkeypatch, bad):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    with pytest.raises(ValueError, match="empty path|names a folder"):
        with atomic_path(bad) as tmp:
            tmp.write_text("x")
    assert sorted(os.listdir(tmp_path)) == ["sub"]
    assert os.listdir(tmp_path / "sub") == []


def test_existing_folder_is_refused(tmp_path):
    with pytest.raises(ValueError, match="names a folder"):
        with atomic_path(tmp_path) as tmp:
            tmp.write_text("x")


def test_temp_name_carries_the_pid_and_stale_ones_are_removed(tmp_path):
    dest = tmp_path / "db.h5"
    dead = _dead_pid()
    stale = tmp_path / f".db.h5.flash_jax-{dead}-abc123.tmp"
    stale.write_text("left by a killed run")
    live = tmp_path / f".db.h5.flash_jax-{os.getppid()}-def456.tmp"  # a live process: kept
    live.write_text("a concurrent writer")
    other = tmp_path / f".other.h5.flash_jax-{dead}-xyz.tmp"  # another destination: kept
    other.write_text("not ours")
    foreign = tmp_path / ".db.h5.unrelated.tmp"  # not our naming scheme: kept
    foreign.write_text("user file")
    with atomic_path(dest) as tmp:
        assert tmp.name.startswith(f".db.h5.flash_jax-{os.getpid()}-")
        assert tmp.name.endswith(".tmp")
        assert not stale.exists()
        tmp.write_text("new")
    assert dest.read_text() == "new"
    assert live.exists() and other.exists() and foreign.exists()


def test_failure_keeps_the_previous_file(tmp_path):
    dest = tmp_path / "out.txt"
    dest.write_text("previous")
    with pytest.raises(RuntimeError):
        with atomic_path(dest) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert dest.read_text() == "previous"
    assert os.listdir(tmp_path) == ["out.txt"]


class _SignalInDel:
    """Sends SIGINT to this process from __del__: Python reports the exception and drops it."""

    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)


def test_a_swallowed_interrupt_still_stops_the_commit(tmp_path, monkeypatch):
    swallowed = []
    monkeypatch.setattr(sys, "unraisablehook", swallowed.append)
    dest = tmp_path / "out.txt"
    dest.write_text("previous")
    with interrupt_guard():
        with pytest.raises(Interrupted) as exc:
            with atomic_path(dest) as tmp:
                tmp.write_text("new")
                obj = _SignalInDel()
                del obj  # the handler's exception lands in __del__ and is swallowed ...
                gc.collect()
                # ... the block goes on as if nothing happened; the commit must not
        assert exc.value.exit_code == 130
    assert dest.read_text() == "previous"
    assert os.listdir(tmp_path) == ["out.txt"]
    # it really was swallowed where it landed
    assert [type(u.exc_value) for u in swallowed] == [Interrupted]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_guard_raises_and_restores_the_handlers(sig):
    before = signal.getsignal(sig)
    with interrupt_guard():
        with pytest.raises(Interrupted) as exc:
            os.kill(os.getpid(), sig)
            for _ in range(1000):  # the handler runs between bytecodes
                pass
        assert exc.value.signum == sig and exc.value.exit_code == 128 + sig
        with pytest.raises(Interrupted):
            check_interrupted()  # still recorded
    assert signal.getsignal(sig) is before
    check_interrupted()  # outside the guard: nothing pending


# --------------------------------------------------------------------------- atomic_hdf5


def _open_hdf5_objects() -> int:
    """Files, groups and datasets open in this process (h5py keeps ~30 datatypes open itself)."""
    import h5py

    h5f = h5py.h5f
    return h5f.get_obj_count(h5f.OBJ_ALL, h5f.OBJ_FILE | h5f.OBJ_GROUP | h5f.OBJ_DATASET)


def _failing_pwrite(budget):
    """os.pwrite that fails with ENOSPC once ``budget`` bytes were written."""
    import errno

    real = os.pwrite
    written = [0]

    def pwrite(fd, data, offset):
        if written[0] + len(data) > budget:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written[0] += len(data)
        return real(fd, data, offset)

    return pwrite


@pytest.mark.parametrize("budget", [0, 100, 5_000, 200_000])
def test_a_failed_hdf5_write_raises_after_closing_every_object(tmp_path, monkeypatch, budget):
    import errno

    import numpy as np

    import flash_jax.atomic as atomic

    dest = tmp_path / "db.h5"
    dest.write_bytes(b"previous")
    assert _open_hdf5_objects() == 0
    monkeypatch.setattr(atomic.os, "pwrite", _failing_pwrite(budget))
    kept = []
    with pytest.raises(OSError) as exc:
        with atomic_hdf5(dest, libver=("v108", "latest")) as f:
            for name in "abc":  # each dataset object dropped at once: HDF5 closes it itself
                f.create_dataset(name, data=np.arange(30_000), chunks=(4096,), fletcher32=True)
            kept.append(f["a"])  # one still referenced when the block ends
    assert exc.value.errno == errno.ENOSPC and "db.h5" in str(exc.value)
    monkeypatch.undo()
    assert _open_hdf5_objects() == 0  # nothing of the failed file is open
    assert not kept[0].id.valid
    gc.collect()
    assert dest.read_bytes() == b"previous"
    assert os.listdir(tmp_path) == ["db.h5"]


def test_an_hdf5_file_written_through_the_sink_reads_back(tmp_path):
    import h5py
    import numpy as np

    data = np.random.default_rng(1).integers(0, 2**32, (5000, 7), dtype=np.uint32)
    with atomic_hdf5(tmp_path / "x.h5", libver=("v108", "latest")) as f:
        f.attrs["n"] = 5000
        f.create_dataset("x", data=data, chunks=(512, 7), maxshape=(None, 7), fletcher32=True)
        f["x"].resize((5001, 7))  # HDF5 reads back what it wrote
        f["x"][5000] = 1
    with h5py.File(tmp_path / "x.h5", "r") as f:
        np.testing.assert_array_equal(f["x"][:5000], data)
        assert f["x"][5000].tolist() == [1] * 7 and f.attrs["n"] == 5000


@pytest.mark.parametrize("guarded", [True, False])
def test_a_signal_during_an_hdf5_write_is_raised_after_it(tmp_path, guarded):
    import numpy as np

    dest = tmp_path / "db.h5"
    dest.write_bytes(b"previous")
    finished = []
    guard = interrupt_guard() if guarded else contextlib.nullcontext()
    with guard:
        with pytest.raises(KeyboardInterrupt) as exc:
            with atomic_hdf5(dest) as f:
                os.kill(os.getpid(), signal.SIGINT)
                for _ in range(1000):  # the handler runs between bytecodes: held, not raised
                    pass
                f.create_dataset("x", data=np.arange(10))
                finished.append(True)
    assert finished == [True]  # the write went on to its end
    assert isinstance(exc.value, Interrupted) == guarded
    assert _open_hdf5_objects() == 0
    assert dest.read_bytes() == b"previous"
    assert os.listdir(tmp_path) == ["db.h5"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_second_signal_during_an_hdf5_write_stops_at_once(tmp_path):
    child = (
        "import os, signal, sys\n"
        "from flash_jax.atomic import atomic_hdf5\n"
        "with atomic_hdf5(sys.argv[1]) as f:\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    for _ in range(10000):\n"
        "        pass\n"
        "    print('not stopped', flush=True)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", child, str(tmp_path / "db.h5")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGINT and "not stopped" not in proc.stdout
    assert not (tmp_path / "db.h5").exists()


def test_the_guard_takes_over_a_signal_held_while_flash_jax_was_imported():
    class Recorder:
        received_signals = [signal.SIGTERM]

        def __call__(self, signum, frame):
            pass

    before = signal.signal(signal.SIGINT, Recorder())
    try:
        with interrupt_guard():
            with pytest.raises(Interrupted) as exc:
                check_interrupted()
            assert exc.value.exit_code == 143
        assert isinstance(signal.getsignal(signal.SIGINT), Recorder)
    finally:
        signal.signal(signal.SIGINT, before)


IMPORT_CHILD = """
import os, signal, sys, threading
# a SIGINT that lands while flash_jax is being imported (sent from inside the import,
# by a thread that waits until the holder is installed)
def send():
    while signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        pass
    os.kill(os.getpid(), signal.SIGINT)
threading.Thread(target=send, daemon=True).start()
try:
    import flash_jax
except KeyboardInterrupt:
    print("raised at the import", signal.getsignal(signal.SIGINT) is signal.default_int_handler)
    sys.exit(0)
print("not raised")
"""


def test_a_ctrl_c_while_flash_jax_is_imported_is_raised_once_the_import_is_done():
    # a script or notebook: the held signal comes back as KeyboardInterrupt at the import,
    # with Python's own handler restored (never swallowed by a JAX callback)
    proc = subprocess.run(
        [sys.executable, "-c", IMPORT_CHILD], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "raised at the import True", proc.stdout + proc.stderr


def test_import_signals_leaves_a_programs_own_handlers_alone():
    from flash_jax import import_signals

    def mine(signum, frame):
        pass

    before = signal.signal(signal.SIGINT, mine)
    try:
        assert import_signals.hold_signals() is None
        assert signal.getsignal(signal.SIGINT) is mine
    finally:
        signal.signal(signal.SIGINT, before)
