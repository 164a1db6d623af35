"""Ctrl-C (SIGINT) and SIGTERM while flash_jax is imported: held, never lost.

Importing flash_jax imports JAX and XLA (about a second, longer on a loaded
machine). A Ctrl-C in that time used to get Python's default handling where
it landed; in JAX's garbage-collection callback that is an "Exception
ignored" line and nothing else, so the program ran on as if never
interrupted. ``flash_jax/__init__.py`` therefore calls :func:`hold_signals`
before anything else and :func:`release_signals` at its end:

* in a program that imports flash_jax (a script, a notebook), a signal that
  arrived meanwhile is delivered again with the previous handler as soon as
  the import is done: Ctrl-C raises ``KeyboardInterrupt`` at the import
  statement, SIGTERM takes its default action;
* in the ``flash-vpr`` command (its console script, or ``python -m
  flash_jax.cli``), the recorder stays installed, and the command's
  :func:`flash_jax.atomic.interrupt_guard` takes the recorded signal over
  (its ``received_signals``): the command stops before any work with exit
  code 130 / 143 and one line.

A second signal while the first is held kills the process at once with the
signal's default action. Nothing is held outside the main thread, or when
the program has installed its own handlers before importing flash_jax.
This module imports only the standard library.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

__all__ = ["SignalRecorder", "hold_signals", "release_signals", "running_flash_vpr"]

HELD = (signal.SIGINT, signal.SIGTERM)  #: the signals held while flash_jax is imported


class SignalRecorder:
    """A signal handler that records the signals it receives.

    Attributes:
      received_signals: the signal numbers received, in order (at most one:
        a second signal kills the process with its default action).
      previous: the handler of each held signal before this one.
    """

    def __init__(self, previous: dict):
        self.received_signals: list[int] = []
        self.previous = previous

    def __call__(self, signum, frame):
        if self.received_signals:  # a second signal: its default action, at once
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        self.received_signals.append(signum)


def running_flash_vpr() -> bool:
    """True when this process is the ``flash-vpr`` command (console script or ``-m``)."""
    argv = getattr(sys, "orig_argv", sys.argv)
    if sys.argv and os.path.basename(sys.argv[0]).startswith("flash-vpr"):
        return True
    return any(a == "-m" and b == "flash_jax.cli" for a, b in zip(argv, argv[1:]))


def hold_signals() -> SignalRecorder | None:
    """Install a :class:`SignalRecorder` for SIGINT and SIGTERM; None where nothing is held.

    Held only in the main thread and only where both signals still have
    Python's default handlers (a program's own handlers are left alone).
    """
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = {s: signal.getsignal(s) for s in HELD}
    defaults = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}
    if any(previous[s] is not defaults[s] for s in HELD):
        return None
    recorder = SignalRecorder(previous)
    for s in HELD:
        signal.signal(s, recorder)
    return recorder


def release_signals(recorder: SignalRecorder | None) -> None:
    """End :func:`hold_signals`: restore the handlers and deliver a held signal again.

    In the ``flash-vpr`` command (:func:`running_flash_vpr`) the recorder
    stays installed for the command's interrupt guard to take over.
    """
    if recorder is None or running_flash_vpr():
        return
    for s in HELD:
        if signal.getsignal(s) is recorder:
            signal.signal(s, recorder.previous[s])
    if recorder.received_signals:
        signal.raise_signal(recorder.received_signals[0])
