"""Damaged reference-database files against ``ReferenceDatabase.load``: a clear error or the data.

Two small valid databases are saved (positions and metadata included): one as
``ReferenceDatabase.save`` writes it (Fletcher-32 on every dataset, SHA-256
over the attributes), one in the layout written before checksums existed.
Each is damaged ``--trials`` times per **target**, the three kinds of damage
in turn (1-3 flipped bits, a truncation, 32 random bytes):

* ``file``: anywhere in the file;
* ``data <name>``: inside the stored chunks of each dataset (``packed``,
  ``popcounts``, ``times_us``, ``positions``), found with h5py's chunk
  index; a truncation cuts the file inside them;
* ``header <name>``: the 96 bytes from each place the name of a dataset or
  attribute is stored (link and attribute messages of the object headers),
  for every dataset and every attribute (``format`` ... ``meta_source``,
  ``positions``' ``kind``);
* ``global heap``: HDF5's global heap collections, where variable-length
  strings live (files written before string attributes were stored inline;
  the layout before checksums here), when the file has one.

Each damaged copy is loaded in a worker process with a time limit of
``--seconds`` (a hang inside HDF5's C code cannot be interrupted: the worker
is killed and replaced; POSIX only) and the outcome counted:

* ``same``: it loaded and equals the original field by field (the damage
  hit bytes nothing reads, e.g. free space or an unused part of a chunk);
* ``different``: it loaded with other contents -- a silent wrong answer;
  possible only in the layout without checksums, where damage to
  ``times_us``/``positions`` cannot be detected;
* ``clear error``: the documented ``ValueError`` naming the file;
* ``hang``: the time limit passed;
* anything else -- another exception, or a ValueError that does not name
  the file -- a traceback a user would see: a bug, listed by type and
  message.

Usage::

    python experiments/database_fuzz.py [--trials 100] [--seconds 5] [--seed 0] [--out DIR]

The committed runs and what they found: ``experiments/results/database_fuzz/notes.md``.

Writes ``results/database_fuzz/database_fuzz.{json,md}`` (atomically).
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as common  # experiments/ is on sys.path when run as a script
import h5py
import integrity_cost
import numpy as np

import flash_jax as fj

KINDS = ("bit flips", "truncation", "random bytes")


def source_database(n: int, seed: int) -> fj.ReferenceDatabase:
    """A valid database of ``n`` random 20x10 frames with positions and metadata."""
    rng = np.random.default_rng(seed)
    frames = rng.random((n, 10, 20)) < 0.3
    packed = fj.pack_frames(frames)
    return fj.ReferenceDatabase(
        packed=packed,
        popcounts=frames.reshape(n, -1).sum(1),
        times_us=np.arange(n) * 125.0,
        config=fj.FrameConfig(sensor_size=(40, 20), frame_size=(20, 10), window_us=125),
        positions=np.cumsum(rng.random((n, 2)), axis=0),
        position_kind="metres",
        metadata={"source": "database_fuzz", "seed": seed},
    )


def save_without_checksums(db: fj.ReferenceDatabase, path: Path) -> None:
    """The layout before checksums, with positions and metadata as ``save`` wrote them then."""
    integrity_cost.save_without_checksums(db, path)
    with h5py.File(path, "r+") as f:
        f.create_dataset("positions", data=db.positions)
        f["positions"].attrs["kind"] = db.position_kind
        for key, value in db.metadata.items():
            f.attrs[f"meta_{key}"] = value


def targets(path: Path) -> dict[str, list[tuple[int, int]]]:
    """Byte ranges ``[(start, stop), ...]`` of the file per target name (module docstring)."""
    data = path.read_bytes()
    found: dict[str, list[tuple[int, int]]] = {"file": [(0, len(data))]}
    names = []
    with h5py.File(path, "r") as f:
        for name in sorted(f.keys()):
            ds = f[name]
            spans = []
            if ds.chunks is None:
                offset = ds.id.get_offset()
                if offset is not None:
                    spans.append((offset, offset + ds.id.get_storage_size()))
            else:
                for i in range(ds.id.get_num_chunks()):
                    info = ds.id.get_chunk_info(i)
                    spans.append((info.byte_offset, info.byte_offset + info.size))
            found[f"data {name}"] = spans
            names.append(name)
            names += [a for a in ds.attrs if a not in names]
        names += sorted(f.attrs)
    i = data.find(b"GCOL")  # global heap collections: signature, version, 3 reserved, size
    heaps = []
    while i >= 0:
        heaps.append((i, min(len(data), i + int.from_bytes(data[i + 8 : i + 16], "little"))))
        i = data.find(b"GCOL", i + 1)
    if heaps:
        found["global heap"] = heaps
    for name in dict.fromkeys(names):
        needle = name.encode()
        spans, i = [], data.find(needle)
        while i >= 0:
            spans.append((i, min(len(data), i + 96)))
            i = data.find(needle, i + 1)
        if spans:
            found[f"header {name}"] = spans
    return found


def damaged(data: bytes, spans: list[tuple[int, int]], trial: int, rng) -> bytes:
    """``data`` with one kind of damage (``KINDS[trial % 3]``) inside one of ``spans``."""
    d = bytearray(data)
    lo, hi = spans[int(rng.integers(0, len(spans)))]
    hi = max(hi, lo + 1)
    kind = trial % 3
    if kind == 0:
        for _ in range(int(rng.integers(1, 4))):
            d[int(rng.integers(lo, hi))] ^= 1 << int(rng.integers(0, 8))
    elif kind == 1:
        d = d[: int(rng.integers(max(lo, 1), hi))]
    else:
        i = int(rng.integers(lo, max(lo + 1, hi - 32)))
        d[i : i + 32] = rng.integers(0, 256, 32).astype(np.uint8).tobytes()
    return bytes(d)


def _same(a: fj.ReferenceDatabase, b: fj.ReferenceDatabase) -> bool:
    return (
        a.config == b.config
        and np.array_equal(a.packed, b.packed)
        and np.array_equal(a.popcounts, b.popcounts)
        and np.array_equal(a.times_us, b.times_us)
        and np.array_equal(a.positions, b.positions)
        and a.position_kind == b.position_kind
        and a.metadata == b.metadata
    )


def outcome(path: Path, original: fj.ReferenceDatabase) -> str:
    """What ``ReferenceDatabase.load(path)`` gives, counted as in the module docstring."""
    try:
        loaded = fj.ReferenceDatabase.load(path)
        return "same" if _same(loaded, original) else "different"
    except ValueError as err:
        if path.name not in str(err):
            return f"ValueError without the file name: {str(err)[:120]}"
        return "clear error"
    except BaseException as err:  # noqa: BLE001 - counting what escapes is the point
        if isinstance(err, KeyboardInterrupt):
            raise
        return f"{type(err).__name__}: {str(err)[:120]}"


class Loader:
    """A worker process that loads damaged files: a hang inside HDF5's C code is killed.

    A SIGALRM cannot stop C code that loops; the worker gets ``seconds`` per
    file, then it is killed (the outcome is ``hang``) and a new one started.
    """

    def __init__(self, frames: int, seed: int, seconds: float):
        self.args, self.seconds, self.proc = (frames, seed), seconds, None

    def _start(self):
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        env["PYTHONPATH"] = os.pathsep.join(
            [str(Path(__file__).resolve().parent.parent), env.get("PYTHONPATH", "")]
        )
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--worker", *map(str, self.args)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        self._line(120.0)  # "ready" once flash_jax is imported

    def _line(self, timeout: float) -> str | None:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        return self.proc.stdout.readline().rstrip("\n") if ready else None

    def __call__(self, path: Path) -> str:
        if self.proc is None or self.proc.poll() is not None:
            self._start()
        self.proc.stdin.write(f"{path}\n")
        self.proc.stdin.flush()
        line = self._line(self.seconds)
        if line is None:
            self.close()
            return "hang"
        return line or f"worker died (exit {self.proc.wait()})"

    def close(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc.stdin.close()
            self.proc.stdout.close()
            self.proc = None


def worker(frames: int, seed: int) -> None:
    original = source_database(frames, seed)
    print("ready", flush=True)
    for line in sys.stdin:
        print(outcome(Path(line.rstrip("\n")), original), flush=True)


COUNTED = ("same", "different", "clear error", "hang")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=100, help="damaged copies per target")
    p.add_argument("--seconds", type=int, default=5, help="time limit per load")
    p.add_argument("--frames", type=int, default=300, help="frames per valid database")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output folder (default results/database_fuzz/)")
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--worker"]:
        worker(int(argv[1]), int(argv[2]))
        return 0
    args = p.parse_args(argv)
    if args.trials < 1 or args.seconds < 1 or args.frames < 1:
        p.error("--trials, --seconds and --frames must be >= 1")
    out = Path(args.out) if args.out else common.RESULTS / "database_fuzz"
    load = Loader(args.frames, args.seed, args.seconds)
    rng = np.random.default_rng(args.seed)
    db = source_database(args.frames, args.seed)
    rows = []
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as name:
            tmp = Path(name)
            files = {"checksummed": tmp / "db.h5", "before checksums": tmp / "old.h5"}
            db.save(files["checksummed"])
            save_without_checksums(db, files["before checksums"])
            for layout, path in files.items():
                data = path.read_bytes()
                for target, spans in targets(path).items():
                    counts: collections.Counter = collections.Counter()
                    for trial in range(args.trials):
                        bad = tmp / "damaged.h5"
                        bad.write_bytes(damaged(data, spans, trial, rng))
                        counts[load(bad)] += 1
                    other = {k: v for k, v in counts.items() if k not in COUNTED}
                    row = {"layout": layout, "target": target, "trials": args.trials}
                    row |= {k.replace(" ", "_"): counts[k] for k in COUNTED} | {"other": other}
                    rows.append(row)
                    print(
                        f"{layout:16s} {target:28s} same {counts['same']:4d}  different "
                        f"{counts['different']:4d}  clear error {counts['clear error']:4d}  "
                        f"hang {counts['hang']:2d}  other {sum(other.values()):3d} {other or ''}"
                    )
    finally:
        load.close()
    seconds = time.perf_counter() - t0
    lines = [
        "# Damaged reference databases against ReferenceDatabase.load",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, h5py {h5py.__version__} (HDF5 {h5py.version.hdf5_version}); "
        f"{args.frames} frames of 20x10 with positions and metadata, {args.trials} damaged copies "
        f"per target ({', '.join(KINDS)}, in turn), seed {args.seed}, {args.seconds} s per load; "
        f"{sum(r['trials'] for r in rows)} loads in {seconds:.0f} s.",
        "",
        "| layout | target | trials | same | different | clear error | hang "
        "| other (a traceback) |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        other = "; ".join(f"{k} x{v}" for k, v in r["other"].items()) or "0"
        counts = " | ".join(
            str(r[k]) for k in ("trials", "same", "different", "clear_error", "hang")
        )
        lines.append(f"| {r['layout']} | {r['target']} | {counts} | {other} |")
    record = {"meta": vars(args) | {"seconds_total": seconds}, "rows": rows}
    paths = common.write_results(out, "database_fuzz", record, "\n".join(lines) + "\n")
    print(f"wrote {paths[0].name}, {paths[1].name} to {out}/")
    return 0


if __name__ == "__main__":
    main()
