"""Process measurements shared by the benchmarks: peak memory, bytes read from disk, page-cache control.

Linux only (``/proc``). Two kinds of resident memory are told apart:

- **private** (``RssAnon``): memory the process allocated itself (tensors, numpy arrays, the Python heap). This
  is what runs a machine out of memory.
- **total** (``VmRSS``/``VmHWM``): private memory plus the pages of memory-mapped files the process has touched
  (``RssFile``). Those pages are the kernel's page cache: shared, clean and dropped under memory pressure, but
  counted in the RSS while they stay mapped.

``read_bytes`` of ``/proc/self/io`` counts what the process caused to be fetched from storage (page-cache
misses, memory-map faults included), so the bytes an epoch reads from disk are its delta after the file's pages
were dropped from the page cache (:func:`drop_file_cache`).
"""

from __future__ import annotations

import mmap
import os
import threading
import time
from pathlib import Path
from typing import Any


def status_kb(field: str) -> int:
    """A ``/proc/self/status`` field in kB (``RssAnon``, ``VmRSS``, ``VmHWM``, ...); 0 when absent."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def read_bytes() -> int:
    """Bytes this process has caused to be read from storage so far."""
    with open("/proc/self/io") as f:
        for line in f:
            if line.startswith("read_bytes:"):
                return int(line.split()[1])
    return 0


def drop_file_cache(path: str | os.PathLike, *mapped: Any) -> None:
    """Drop ``path``'s pages from this process's mappings and from the page cache, so the next reads hit the disk.

    Args:
        path: The file.
        mapped: Every ``numpy.memmap`` (anything with an ``_mmap`` attribute) mapping the file in this process:
            their pages are unmapped first (``MADV_DONTNEED``), since the kernel keeps mapped pages in the cache.
    """
    for m in mapped:
        mm = getattr(m, "_mmap", None)
        if mm is not None and hasattr(mm, "madvise"):
            mm.madvise(mmap.MADV_DONTNEED)
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fdatasync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def sync_and_drop(path: str | os.PathLike) -> None:
    """Flush a freshly written file to disk and drop it from the page cache (a writer's pages are cached)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


class PeakMemory:
    """Samples this process's private and total RSS in a thread while a block runs.

    ``with PeakMemory() as pm: ...`` then ``pm.private_mb`` (peak ``RssAnon``) and ``pm.total_mb`` (peak
    ``VmRSS``), sampled every ``interval`` s and at entry and exit. The kernel's own peak (``VmHWM``, exact, since
    the process started) is left alone, so :func:`status_kb` ("VmHWM") still gives the process's peak.
    """

    def __init__(self, interval: float = 0.02) -> None:
        self.interval = interval
        self._peak_anon_kb = 0
        self._peak_rss_kb = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.private_mb = 0.0
        self.total_mb = 0.0

    def _sample(self) -> None:
        self._peak_anon_kb = max(self._peak_anon_kb, status_kb("RssAnon"))
        self._peak_rss_kb = max(self._peak_rss_kb, status_kb("VmRSS"))

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._sample()

    def __enter__(self) -> PeakMemory:
        self._sample()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._sample()
        self.private_mb = self._peak_anon_kb / 1024
        self.total_mb = self._peak_rss_kb / 1024


class Phase:
    """Wall time, process CPU time, bytes read from disk and peak memory of a block.

    ``with Phase() as p: ...`` then ``p.result()``: ``{"wall_s", "cpu_s", "read_mb", "private_mb", "total_mb"}``.
    """

    def __init__(self) -> None:
        self._mem = PeakMemory()
        self.wall_s = self.cpu_s = 0.0
        self.read = 0

    def __enter__(self) -> Phase:
        self._mem.__enter__()
        self._r0 = read_bytes()
        self._c0 = time.process_time()
        self._w0 = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.wall_s = time.perf_counter() - self._w0
        self.cpu_s = time.process_time() - self._c0
        self.read = read_bytes() - self._r0
        self._mem.__exit__(*exc)

    def result(self) -> dict[str, float]:
        return {
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "read_mb": self.read / 2**20,
            "private_mb": self._mem.private_mb,
            "total_mb": self._mem.total_mb,
        }


def file_mb(path: str | os.PathLike) -> float:
    return Path(path).stat().st_size / 2**20
