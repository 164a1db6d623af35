"""flash_jax.atomic: atomic writes, stale temporary files, interrupts that cannot be lost."""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys

import pytest

from flash_jax.atomic import Interrupted, atomic_path, check_interrupted, interrupt_guard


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
