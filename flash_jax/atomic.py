"""Atomic file writes and interrupt-safe commits.

Every file flash_jax writes appears whole or not at all: :func:`atomic_path`
writes to a temporary file beside the destination and renames it into place
only when the block succeeded.

Temporary files are named ``.<name>.flash_jax-<pid>-<random>.tmp`` (``<name>``
the destination's file name, ``<pid>`` the writing process). A process killed
with SIGKILL cannot remove its temporary file; the next :func:`atomic_path`
for the same destination removes every such file whose process no longer
exists (files of live processes, e.g. a concurrent writer, are left alone).

:func:`interrupt_guard` (used by the command line) turns SIGINT and SIGTERM
into a recorded :class:`Interrupted` exception. Python may deliver a signal
while a garbage-collection callback runs, where the exception is printed as
"Exception ignored" and lost; the guard remembers the signal, and
:func:`check_interrupted` (called by :func:`atomic_path` before it renames
the temporary file into place) raises it again, so an interrupted command
never replaces its previous output.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

__all__ = ["Interrupted", "atomic_path", "check_interrupted", "interrupt_guard"]

_TMP_TAG = "flash_jax"
_pending_signal: int | None = None


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM received under :func:`interrupt_guard`.

    Attributes:
      signum: the signal number; ``exit_code`` is ``128 + signum`` (130 for
        SIGINT, 143 for SIGTERM), the shell convention.
    """

    def __init__(self, signum: int):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by someone else
        return True
    return True


def _remove_stale(folder: Path, name: str) -> None:
    """Remove temporary files for ``name`` left in ``folder`` by processes that are gone."""
    pattern = re.compile(rf"^\.{re.escape(name)}\.{_TMP_TAG}-(\d+)-[^.]+\.tmp$")
    with contextlib.suppress(OSError):
        for entry in os.scandir(folder):
            m = pattern.match(entry.name)
            if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it onto ``path`` on success.

    The temporary file lives in the destination folder (so :func:`os.replace`
    is atomic on POSIX and Windows) and is removed if the block raises, so an
    interrupted write leaves any previous file intact and no debris behind.
    Stale temporary files of the same destination from dead processes are
    removed first (module docstring). A signal recorded by
    :func:`interrupt_guard` is raised before the rename.

    Raises:
      ValueError: ``path`` is empty or names a folder.
      FileNotFoundError: the destination folder does not exist.

    Example::

        with atomic_path("db.h5") as tmp:
            with h5py.File(tmp, "w") as f:
                ...
    """
    raw = os.fspath(path)
    if not str(raw).strip():
        raise ValueError("cannot write to an empty path; give a file name")
    path = Path(raw)
    if path.is_dir() or str(raw).endswith(("/", os.sep)) or path.name in ("", ".", ".."):
        raise ValueError(f"cannot write {str(raw)!r}: it names a folder, give a file name")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise FileNotFoundError(f"cannot write {path}: folder {folder} does not exist")
    _remove_stale(folder, path.name)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.{_TMP_TAG}-{os.getpid()}-", suffix=".tmp", dir=folder
    )
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp creates the file 0600; give the result the permissions of a plain open()
        os.chmod(tmp, 0o666 & ~_umask())
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        check_interrupted()
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def check_interrupted() -> None:
    """Raise :class:`Interrupted` if :func:`interrupt_guard` recorded a signal.

    A no-op outside the guard. Cheap: call it at any safe point.
    """
    if _pending_signal is not None:
        raise Interrupted(_pending_signal)


def interrupted_signal() -> int | None:
    """The signal recorded by the active :func:`interrupt_guard`, or None."""
    return _pending_signal


@contextlib.contextmanager
def interrupt_guard(signals=(signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """Record SIGINT/SIGTERM and raise :class:`Interrupted` for them (main thread only).

    The first signal is recorded (see :func:`check_interrupted`) and raised
    where it lands; a second one of the same kind gets Python's default
    handling (a second Ctrl-C stops at once). The previous handlers are
    restored on exit. Outside the main thread this is a no-op.
    """
    global _pending_signal
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in signals}

    def handler(signum, frame):
        global _pending_signal
        if _pending_signal is None:
            _pending_signal = signum
        signal.signal(
            signum, signal.SIG_DFL if signum != signal.SIGINT else signal.default_int_handler
        )
        raise Interrupted(signum)

    _pending_signal = None
    for s in signals:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _pending_signal = None
