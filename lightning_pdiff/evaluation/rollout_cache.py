"""A disk cache of the archive's own rollouts, so that evaluating many models on one archive rolls it out once.

``pdiff evaluate reconstruct`` rolls out three sets of policies per seed: the archive's originals, the model's
policies and the originals again with fresh keys (the noise floor). Two of the three do not depend on the model:
on a 1,235-elite, 1000-step archive at 10 episodes each pass takes 12 minutes on one core, so the cache turns a
model's evaluation from three passes into one after the first model.

An entry is keyed by everything the result depends on: the exact bytes of the policies and their observation
statistics, the compiled rollout's settings (env, backend, episodes, horizon, chunk size, ...), the reset-key
seed, and the platform (rollout package versions and the CPU's vector extensions: XLA compiles for the host, so
another machine may differ in the last bits). A changed input is a new key, never a stale hit.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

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

    Reads that fail (a truncated or foreign file) count as misses; writes are atomic, so two processes filling
    the same cache never leave half a file.

    Attributes:
        hits: Entries this object found (rollouts it did not have to run).
        writes: Entries this object stored.
    """

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self.hits = 0
        self.writes = 0

    def _path(self, key: str) -> Path:
        return self.directory / f"{key}.npz"

    def get(self, key: str) -> dict[str, np.ndarray] | None:
        path = self._path(key)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                entry = {name: data[name] for name in data.files}
        except (OSError, ValueError, EOFError):
            return None
        self.hits += 1
        return entry

    def put(self, key: str, arrays: dict[str, np.ndarray]) -> Path:
        from lightning_pdiff.archive.files import write_atomic

        buf = io.BytesIO()
        np.savez(buf, **arrays)
        path = write_atomic(self._path(key), buf.getvalue())
        self.writes += 1
        return path
