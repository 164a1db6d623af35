"""The machine: RSS sampling, L3 size, streaming bandwidth, environment."""

from __future__ import annotations

import os
import platform
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# --------------------------------------------------------------------------- machine


def _rss() -> int:
    try:
        import psutil

        return int(psutil.Process().memory_info().rss)
    except ImportError:  # resource: the process-lifetime peak only
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


class RssSampler:
    """Peak RSS of this process while the ``with`` block runs (psutil, every 2 ms)."""

    def __enter__(self):
        self.before = _rss()
        self.peak = self.before
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def _loop(self):
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, _rss())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss())


def l3_bytes() -> tuple[int | None, str]:
    """The largest CPU cache in bytes and where it was read (sysfs, else lscpu)."""
    base = Path("/sys/devices/system/cpu/cpu0/cache")
    best, source = None, "unknown"
    for index in sorted(base.glob("index*")):
        try:
            level = int((index / "level").read_text())
            text = (index / "size").read_text().strip().upper()
        except (OSError, ValueError):
            continue
        scale = {"K": 1024, "M": 1024**2, "G": 1024**3}.get(text[-1], 1)
        size = int(text.rstrip("KMG")) * scale
        if level >= 3 and (best is None or size > best):
            best, source = size, f"{index}/size (L{level}: {text})"
    return best, source


def measure_bandwidth(n_bytes: int) -> dict:
    """Streaming-read bandwidth: best of 3 reductions over a ``n_bytes`` uint32 array."""
    a = np.ones(max(1, n_bytes // 4), np.uint32)
    threads = os.cpu_count() or 1
    out = {"array_bytes": int(a.nbytes), "threads": threads}

    def best_of(fn) -> float:
        fn()
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return a.nbytes / min(times)

    def reduce(part):
        return np.add.reduce(part, dtype=np.uint32)  # wraps: only the read matters

    out["numpy_1_thread_B_per_s"] = best_of(lambda: reduce(a))
    parts = np.array_split(a, threads)
    with ThreadPoolExecutor(threads) as pool:
        out["numpy_all_threads_B_per_s"] = best_of(lambda: list(pool.map(reduce, parts)))
    dev = jnp.asarray(a)
    total = jax.jit(lambda x: jnp.sum(x, dtype=jnp.uint32))
    out["jax_sum_B_per_s"] = best_of(lambda: total(dev).block_until_ready())
    on_cpu = jax.default_backend() == "cpu"
    keys = ("numpy_1_thread_B_per_s", "numpy_all_threads_B_per_s", "jax_sum_B_per_s")
    out["streaming_B_per_s"] = max(out[k] for k in keys) if on_cpu else out["jax_sum_B_per_s"]
    out["used_for_fractions"] = (
        "the fastest of the three (the database lives in host memory)"
        if on_cpu
        else "jax_sum (device memory)"
    )
    return out


def environment() -> dict:
    try:
        import faiss

        faiss_info = {"version": faiss.__version__, "threads": faiss.omp_get_max_threads()}
    except ImportError:
        faiss_info = None
    devices = jax.devices()
    device = devices[0]
    info = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": cpu_model(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "faiss": faiss_info,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in devices],
        "device_kind": getattr(device, "device_kind", device.platform),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    try:
        import psutil

        info["memory_total_bytes"] = int(psutil.virtual_memory().total)
    except ImportError:
        pass
    return info


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the platform's processor or machine."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def available_memory() -> int:
    if jax.default_backend() != "cpu":
        stats = jax.devices()[0].memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"])
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:
        return 4 << 30
