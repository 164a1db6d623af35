"""``flash-vpr``'s launcher: SIGINT and SIGTERM are recorded from the first instant.

Importing flash_jax (JAX, XLA) takes about a second, longer on a loaded
machine. A Ctrl-C in that time got Python's default handling: a
KeyboardInterrupt traceback, or, when it landed in JAX's garbage-collection
callback (``_xla_gc_callback``), an "Exception ignored" line and nothing
else -- the command then ran to its end and replaced its output with exit
code 0. This module imports only the standard library before it installs a
handler that records SIGINT/SIGTERM; it then imports :mod:`flash_jax.cli`,
whose :func:`flash_jax.atomic.interrupt_guard` takes the recorded signal
over (the handler's ``received_signals``), so the command stops before any
work with exit code 130 / 143 and the one line ``flash-vpr: interrupted``.
A second signal while flash_jax is imported kills the process at once with
the signal's default action. A signal that arrives before Python runs this
module (interpreter start-up, some tens of milliseconds) or once the command
has returned and Python tears down (the output is then committed and
reported) gets the system's or Python's default handling.

The ``flash-vpr`` console script runs :func:`main`; ``python -m flash_vpr``
too.
"""

from __future__ import annotations

import os
import signal
import sys


class _Recorder:
    """A signal handler that records the signals it receives (``received_signals``)."""

    def __init__(self):
        self.received_signals: list[int] = []

    def __call__(self, signum, frame):
        if self.received_signals:  # a second signal: its default action, at once
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        self.received_signals.append(signum)


def main(argv=None) -> int:
    """Run ``flash-vpr`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    recorder = _Recorder()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, recorder)
    from flash_jax.cli import main as cli_main

    # the recorder stays installed after the command: a signal once its work is committed
    # (while the process exits) is recorded and ignored, not a KeyboardInterrupt traceback
    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
