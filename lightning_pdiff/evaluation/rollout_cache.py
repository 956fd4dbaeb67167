"""A disk cache of the archive's own rollouts, so that evaluating many models on one archive rolls it out once.

``pdiff evaluate reconstruct`` rolls out three sets of policies per seed: the archive's originals, the model's
policies and the originals again with fresh keys (the noise floor). Two of the three do not depend on the model:
on a large, long-horizon archive each pass is the costly part of an evaluation, so the cache turns a
model's evaluation from three passes into one after the first model.

An entry is keyed by everything the result depends on: the exact bytes of the policies and their observation
statistics, the compiled rollout's settings (env, backend, episodes, horizon, chunk size, ...), the reset-key
seed, and the platform (rollout package versions and the CPU's vector extensions: XLA compiles for the host, so
another machine may differ in the last bits). A changed input is a new key, never a stale hit.

The cache only saves time, so it never stops a run: a damaged entry (truncated, a flipped byte) reads as a miss
with a warning naming its file, and is rewritten by the next :meth:`RolloutCache.put`; a folder that cannot be
written is reported once, and the run goes on without storing its passes.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import zipfile
import zlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lightning_pdiff.archive.files import folder_problem, write_atomic

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

#: What reading a damaged ``.npz`` raises: a truncated file or a flipped byte in the zip structure or a stored
#: member's data (its CRC) gives ``BadZipFile``, one in a compressed member ``zlib.error``, one in the compression or
#: flag fields ``NotImplementedError``, one in an array's header ``ValueError``, an empty file ``EOFError``.
_DAMAGED = (OSError, ValueError, EOFError, NotImplementedError, zipfile.BadZipFile, zlib.error)

#: How to get round a cache folder that cannot be written.
ADVICE = "choose another folder with --rollout-cache DIR or PDIFF_CACHE_DIR=DIR, or pass --no-rollout-cache"

#: Bumped whenever the meaning of a cached entry changes.
CACHE_VERSION = 1


def default_cache_dir() -> Path:
    """``$PDIFF_CACHE_DIR``, else ``$XDG_CACHE_HOME/lightning_pdiff/rollouts`` (``~/.cache`` by default)."""
    if os.environ.get("PDIFF_CACHE_DIR"):
        return Path(os.environ["PDIFF_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "lightning_pdiff" / "rollouts"


def _platform_fingerprint() -> dict[str, Any]:
    from lightning_pdiff.platform import ROLLOUT_PACKAGES, cpu_info, package_versions

    return {"packages": package_versions(ROLLOUT_PACKAGES),
            "cpu": cpu_info()}


def rollout_key(evaluator: Any, policies: tuple[torch.Tensor, ...], seed: int) -> str:
    """The cache key of rolling ``policies`` out with ``evaluator`` and reset-key ``seed``."""
    h = hashlib.sha256()
    for t in policies:
        arr = np.ascontiguousarray(t.detach().cpu().float().numpy())
        h.update(repr(arr.shape).encode())
        h.update(arr.tobytes())
    h.update(json.dumps({
        "version": CACHE_VERSION,
        "rollout": repr(getattr(evaluator, "_key", type(evaluator).__name__)),
        "seed": int(seed),
        "platform": _platform_fingerprint(),
    }, sort_keys=True).encode())
    return h.hexdigest()


class RolloutCache:
    """Rollout results stored as ``<key>.npz`` files in ``directory`` (created on first write).

    Reads that fail (a truncated or damaged file) count as misses, with a warning naming the file; writes are
    atomic, so two processes filling the same cache never leave half a file. A folder that cannot be written (a
    read-only file system, a path through a regular file, a full disk) is reported once, when the cache is made
    or at the first failed write, and entries are then no longer stored: the rollouts still return their results.

    Attributes:
        hits: Entries this object found (rollouts it did not have to run).
        writes: Entries this object stored.
        write_error: Why entries are not stored (``None`` while they are).
    """

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self.hits = 0
        self.writes = 0
        self.write_error: OSError | None = None
        problem = folder_problem(self.directory, create=False)
        if problem is not None:
            self._stop_writing(problem)

    def _path(self, key: str) -> Path:
        return self.directory / f"{key}.npz"

    def _stop_writing(self, error: OSError) -> None:
        self.write_error = error
        why = error.strerror or str(error)
        log.warning("rollout cache %s: cannot store entries in it (%s); going on without storing new ones (%s)",
                    self.directory, why, ADVICE)

    def get(self, key: str) -> dict[str, np.ndarray] | None:
        """The stored entry of ``key``, or ``None`` when there is none or it cannot be read."""
        path = self._path(key)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                entry = {name: data[name] for name in data.files}
        except _DAMAGED as e:
            log.warning("%s: cannot read this rollout-cache entry, damaged or truncated (%s: %s); rolling it out "
                        "again%s", path, type(e).__name__, e, "" if self.write_error else " and rewriting it")
            return None
        self.hits += 1
        return entry

    def put(self, key: str, arrays: dict[str, np.ndarray]) -> Path | None:
        """Store ``arrays`` as ``key``'s entry (replacing a damaged one); returns its file, or ``None`` when the
        folder cannot be written (warned about once)."""
        if self.write_error is not None:
            return None
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        try:
            path = write_atomic(self._path(key), buf.getvalue())
        except OSError as e:
            self._stop_writing(e.__cause__ if isinstance(e.__cause__, OSError) else e)
            return None
        self.writes += 1
        return path
