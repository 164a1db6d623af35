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

:func:`atomic_hdf5` is the one way the package writes an HDF5 file: an
:func:`atomic_path` whose HDF5 I/O cannot fail inside HDF5 and whose writes
cannot be interrupted half-way, so a full disk or a Ctrl-C during a save
leaves no HDF5 object behind to crash the process later.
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

__all__ = [
    "Interrupted",
    "atomic_hdf5",
    "atomic_path",
    "check_interrupted",
    "interrupt_guard",
    "interrupted_signal",
]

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

    HDF5 files are written with :func:`atomic_hdf5`, which builds on this.

    Example::

        with atomic_path("table.csv") as tmp:
            tmp.write_text(text)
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

    A previous handler with a ``received_signals`` list hands its signals
    over: the first one is recorded as if it had arrived under the guard
    (raised by the first :func:`check_interrupted`).
    :mod:`flash_jax.import_signals` records signals that way while flash_jax
    is imported by ``flash-vpr``, before any guard can exist.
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
    for h in previous.values():  # installed first, then read: none falls between the two
        received = getattr(h, "received_signals", None) or ()
        if received and _pending_signal is None:
            _pending_signal = received[0]
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _pending_signal = None


# --------------------------------------------------------------------------- HDF5 files

#: Bytes written after a failed write that :class:`_WriteSink` keeps in memory, so that
#: HDF5 reads back what it wrote while it closes the doomed file; beyond, writes are dropped.
_SINK_MEMORY = 64 << 20


def _pwrite(fd: int, data, offset: int) -> int:
    """``os.pwrite``; on systems without it (Windows) a seek and a write (one writer)."""
    if hasattr(os, "pwrite"):
        return os.pwrite(fd, data, offset)
    os.lseek(fd, offset, os.SEEK_SET)
    return os.write(fd, data)


def _pread_into(fd: int, view, offset: int) -> int:
    """Read into ``view`` at ``offset``; the bytes read (0 at the end of the file)."""
    if hasattr(os, "preadv"):
        return os.preadv(fd, [view], offset)
    os.lseek(fd, offset, os.SEEK_SET)
    data = os.read(fd, len(view))
    view[: len(data)] = data
    return len(data)


class _WriteSink:
    """The file under h5py's ``fileobj`` driver while a new HDF5 file is written.

    No call ever fails. HDF5 cannot recover from a write that fails while it
    closes an object (a dataset releasing its chunk cache when its Python
    object is collected, the file flushing its metadata): the identifier
    stays registered over a half-freed object, h5py prints "Exception
    ignored in ObjectID.__dealloc__" and a later garbage collection or the
    interpreter's exit crashes (exit 139). So the first ``OSError`` (ENOSPC,
    EFBIG, EIO, ...) is kept in :attr:`failure`; later writes go to memory
    (up to :data:`_SINK_MEMORY` bytes, then they are dropped) so that HDF5
    reads back what it wrote; every object closes normally, and
    :func:`atomic_hdf5` raises the kept error after the file is closed.
    Writes go straight to the descriptor (``os.pwrite``), no buffering.
    """

    def __init__(self, path):
        flags = os.O_RDWR | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
        self._fd = os.open(path, flags)
        self._pos = 0
        self._eof = 0
        self._memory: list[tuple[int, bytes]] = []
        self._kept = 0
        self.failure: OSError | None = None

    # the methods h5py's driver calls: seek, tell, readinto, write, truncate, flush (and
    # read, by which h5py recognises a file object)
    def read(self, size: int = -1) -> bytes:
        buffer = bytearray(max(0, self._eof - self._pos) if size < 0 else size)
        self.readinto(buffer)
        return bytes(buffer)

    def seek(self, offset: int, whence: int = 0) -> int:
        base = (0, self._pos, self._eof)[whence]
        self._pos = base + offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def readinto(self, buffer) -> int:
        view = memoryview(buffer).cast("B")
        pos, n = self._pos, len(view)
        done = 0
        if self.failure is None or pos < self._eof:
            try:
                while done < n:
                    got = _pread_into(self._fd, view[done:], pos + done)
                    if got == 0:
                        break
                    done += got
            except OSError as err:
                self._fail(err)
        view[done:] = bytes(n - done)
        for start, data in self._memory:  # in write order: later writes win
            lo, hi = max(start, pos), min(start + len(data), pos + n)
            if lo < hi:
                view[lo - pos : hi - pos] = data[lo - start : hi - start]
        self._pos = pos + n
        return n

    def write(self, buffer) -> int:
        view = memoryview(buffer).cast("B")
        pos, n = self._pos, len(view)
        done = 0
        if self.failure is None:
            try:
                while done < n:
                    done += _pwrite(self._fd, view[done:], pos + done)
            except OSError as err:
                self._fail(err)
        if done < n and self._kept + n - done <= _SINK_MEMORY:
            self._memory.append((pos + done, bytes(view[done:])))
            self._kept += n - done
        self._pos = pos + n
        self._eof = max(self._eof, self._pos)
        return n

    def truncate(self, size: int | None = None) -> int:
        size = self._pos if size is None else size
        if self.failure is None:
            try:
                os.ftruncate(self._fd, size)
            except OSError as err:
                self._fail(err)
        self._eof = size
        return size

    def flush(self) -> None:
        pass  # nothing is buffered; atomic_path syncs the finished file

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)
        self._memory = []

    def _fail(self, err: OSError) -> None:
        if self.failure is None:
            self.failure = err


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT/SIGTERM that Python would raise as an exception until the block ends.

    In the main thread, a signal whose handler is a Python function (Python's
    default SIGINT handler, :func:`interrupt_guard`'s) is recorded instead of
    raised, and given to that handler when the block ends; a second one
    while held kills the process at once with the signal's default action (a
    second Ctrl-C stops at once; the temporary file it leaves is removed by
    the next write of the same destination). Signals whose handler is
    ``SIG_DFL`` or ``SIG_IGN`` keep it. Elsewhere a no-op (Python runs signal
    handlers in the main thread only).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    previous = {s: h for s, h in previous.items() if callable(h)}
    held: list[int] = []

    def hold(signum, frame):
        if held:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        held.append(signum)

    for s in previous:
        signal.signal(s, hold)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if held:
            previous[held[0]](held[0], None)


@contextlib.contextmanager
def atomic_hdf5(path, **file_options):
    """Write a new HDF5 file at ``path`` atomically: yields the open ``h5py.File``.

    :func:`atomic_path` (a temporary file renamed into place when the block
    succeeds), with two guarantees for HDF5:

    * **a failed write leaves nothing behind.** HDF5 does its I/O through a
      file object that never reports a failure to it (:class:`_WriteSink`);
      the first ``OSError`` (a full disk: ENOSPC; a file-size limit: EFBIG;
      EIO) is raised when the block ends, after the file and every object in
      it are closed, and the temporary file is removed. The previous file at
      ``path`` is untouched, and the process can go on (save elsewhere, load,
      search): no HDF5 object of the failed file is left to flush later;
    * **a signal cannot stop HDF5 half-way.** SIGINT/SIGTERM handled by
      Python are held while the block runs and raised when it ends (before
      the rename, so nothing is committed); a second one kills the process at
      once.

    The work done after a failed write goes on to the end of the block (to
    memory or nowhere), so the block costs what a successful write would.

    Args:
      path: the destination file.
      file_options: passed to ``h5py.File`` (e.g. ``libver``); the driver
        is h5py's ``fileobj`` driver.

    Raises:
      OSError: the write failed (``errno`` as the system gave it; the
        message names ``path``).
      ValueError / FileNotFoundError: as :func:`atomic_path`.

    Example::

        with atomic_hdf5("db.h5", libver=("v108", "latest")) as f:
            f.create_dataset("x", data=x)
    """
    import h5py

    with atomic_path(path) as tmp, _signals_held():
        sink = _WriteSink(tmp)
        try:
            f = h5py.File(sink, "w", **file_options)
            try:
                yield f
            finally:
                f.close()  # every object of the file, and the file
        finally:
            sink.close()
        if sink.failure is not None:
            err = sink.failure
            raise OSError(err.errno, err.strerror, str(path)) from err
