"""SIGINT at random times during ``flash-vpr index``: never lost, never a traceback (not a test).

The longer version of ``tests/test_interrupts.py``'s twenty-signal test.
``--runs`` times, ``python -m flash_jax.cli index`` (what the console
script runs) builds a database over a previous output; once flash_jax's
import-time signal holder is in place (``/proc/<pid>/status`` shows SIGTERM caught: Linux
only), SIGINT is sent after a random delay, uniform over the length of one
uninterrupted run. Each run is classified:

* ``stopped``: exit 130, stderr exactly ``flash-vpr: interrupted``, the
  previous output untouched, no temporary file;
* ``after commit``: the signal came once the new database was committed
  (exit 130 with the one line, exit 0 with the command's report, or -2 while
  Python tears down, with nothing on stderr), the output is the complete
  new database;
* anything else -- another exit code, more stderr (an "Exception ignored
  ... KeyboardInterrupt" with exit 0 is a lost interrupt: the command ran on
  and replaced its output), a half-written output, a temporary file left: a
  lost or mishandled interrupt, listed.

    python experiments/interrupt_fuzz.py [--runs 100] [--seed 0] [--out DIR]

The committed runs: ``experiments/results/interrupt_fuzz/notes.md``.

Writes ``results/interrupt_fuzz/interrupt_fuzz.{json,md}`` (atomically).
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as common  # experiments/ is on sys.path when run as a script
import numpy as np

import flash_jax as fj

REPO = Path(__file__).resolve().parent.parent


def _env() -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return env


def _caught(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("SigCgt:"):
                return int(line.split()[1], 16)
    return 0


def start(events: Path, out: Path, module: str = "flash_jax.cli"):
    """The command, started; returns ``(process, time its signal holder was seen)``.

    The holder is :mod:`flash_jax.import_signals`, installed as the import
    of flash_jax begins (``/proc/<pid>/status`` shows SIGTERM caught).
    """
    cmd = [sys.executable, "-m", module, "index", str(events), "--window", "1ms"]
    cmd += ["--frame-size", "16x8", "--out", str(out)]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env()
    )
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60 and proc.poll() is None:
        try:
            if _caught(proc.pid) >> (signal.SIGTERM - 1) & 1:
                break
        except OSError:
            break
        time.sleep(0.002)
    return proc, time.monotonic()


def classify(rc: int, stdout: str, stderr: str, out: Path, complete: bytes) -> str:
    data = out.read_bytes()
    clean = os.listdir(out.parent) == [out.name]
    if rc == 130 and stderr == "flash-vpr: interrupted\n" and data == b"previous" and clean:
        return "stopped"
    finished = data == complete and clean
    if finished and (
        (rc == 130 and stderr == "flash-vpr: interrupted\n")
        or (rc in (0, -2) and "indexed" in stdout and not stderr)
    ):
        return "after commit"
    state = "previous" if data == b"previous" else "new" if data == complete else "other"
    return f"exit {rc}, output {state}, temp left {not clean}, stderr {stderr[-200:]!r}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output folder (default results/interrupt_fuzz/)")
    args = p.parse_args(argv)
    if not os.path.exists("/proc/self/status"):
        p.error("reads /proc/<pid>/status: Linux only")
    out_dir = Path(args.out) if args.out else common.RESULTS / "interrupt_fuzz"
    rng = random.Random(args.seed)
    counts: collections.Counter = collections.Counter()
    load = os.getloadavg()
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        r = np.random.default_rng(0)
        n = 20_000
        ev = fj.make_events(
            np.sort(r.integers(0, 200_000, n)),
            r.integers(0, 32, n),
            r.integers(0, 16, n),
            r.integers(0, 2, n),
            sensor_size=(32, 16),
        )
        events = tmp / "events.h5"
        fj.save_events(events, ev, sensor_size=(32, 16))
        (tmp / "out").mkdir()
        out = tmp / "out" / "db.h5"
        proc, ready = start(events, out)
        _, stderr = proc.communicate(timeout=300)
        span = time.monotonic() - ready
        if proc.returncode != 0:
            raise SystemExit(f"the uninterrupted run failed: {stderr}")
        complete = out.read_bytes()
        for i in range(args.runs):
            out.write_bytes(b"previous")
            proc, ready = start(events, out)
            time.sleep(max(0.0, ready + rng.uniform(0, span) - time.monotonic()))
            proc.send_signal(signal.SIGINT)
            stdout, stderr = proc.communicate(timeout=300)
            kind = classify(proc.returncode, stdout, stderr, out, complete)
            counts[kind] += 1
            print(f"{i:4d} {kind}", flush=True)
            for extra in out.parent.iterdir():
                if extra != out:
                    extra.unlink()
    seconds = time.perf_counter() - t_start
    other = {k: v for k, v in counts.items() if k not in ("stopped", "after commit")}
    lines = [
        "# SIGINT at random times during flash-vpr index",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, load average {load[0]:.1f} at the start (shared); "
        f"`python -m flash_jax.cli`; {args.runs} runs, seed {args.seed}, delays uniform over "
        f"{span:.2f} s (one uninterrupted run, from the signal holder being in place); "
        f"{seconds:.0f} s.",
        "",
        "| outcome | runs |",
        "|---|---:|",
        f"| stopped (130, one line, previous output) | {counts['stopped']} |",
        f"| after commit (complete new output) | {counts['after commit']} |",
        f"| other: lost or mishandled | {sum(other.values())} |",
        *(f"| - {k} | {v} |" for k, v in other.items()),
        "",
    ]
    record = {
        "meta": vars(args) | {"span_s": span, "seconds": seconds, "load_average": load},
        "counts": dict(counts),
    }
    paths = common.write_results(out_dir, "interrupt_fuzz", record, "\n".join(lines))
    print(f"wrote {paths[0].name}, {paths[1].name} to {out_dir}/")
    return 0


if __name__ == "__main__":
    main()
