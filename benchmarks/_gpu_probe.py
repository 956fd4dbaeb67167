"""The ``fit`` part of ``benchmarks/gpu_check.py``: a callback put into ``pdiff fit`` that records, after each
validation (so after the rollout callback), the rollout metrics and what torch and JAX hold on the GPU, from
inside the training process. Also the memory readers the check uses elsewhere.

    --trainer.callbacks+='{"class_path": "_gpu_probe.FitProbe", "init_args": {"out": "probe.jsonl"}}'

(with ``benchmarks/`` on ``PYTHONPATH``). One JSON line per validation.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import lightning as L


def cuda_memory() -> dict[str, float]:
    """torch's peak allocations and the whole GPU's use (every framework and process), in MB; ``{}`` without CUDA."""
    import torch

    if not torch.cuda.is_available():
        return {}
    free, total = torch.cuda.mem_get_info()
    return {
        "torch_max_allocated_mb": torch.cuda.max_memory_allocated() / 2**20,
        "torch_max_reserved_mb": torch.cuda.max_memory_reserved() / 2**20,
        "gpu_used_mb": (total - free) / 2**20,
        "gpu_total_mb": total / 2**20,
    }


def jax_memory() -> dict[str, Any]:
    """JAX's backend and devices, and the memory JAX holds on its first accelerator (``memory_stats``)."""
    import jax

    out: dict[str, Any] = {"jax_backend": jax.default_backend(), "jax_devices": [str(d) for d in jax.devices()],
                           "jax_cuda_visible_devices": jax.config.read("jax_cuda_visible_devices")}
    for d in jax.devices():
        if d.platform != "cpu":
            stats = d.memory_stats() or {}
            for key in ("bytes_in_use", "peak_bytes_in_use", "bytes_limit", "bytes_reserved", "pool_bytes"):
                if key in stats:
                    out[f"jax_{key}_mb"] = stats[key] / 2**20
            break
    return out


class FitProbe(L.Callback):
    """Append ``{pid, epoch, since_fit_start_s, module_device, rollout, <torch and JAX memory>}`` to ``out``
    after every (non-sanity) validation.

    Args:
        out: A JSON-lines file (appended to).
    """

    def __init__(self, out: str) -> None:
        super().__init__()
        self.out = Path(out)
        self._t0 = time.perf_counter()

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._t0 = time.perf_counter()

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        from lightning_pdiff.callbacks import RolloutEvaluation

        rollout = next((cb for cb in trainer.callbacks if isinstance(cb, RolloutEvaluation)), None)
        record: dict[str, Any] = {
            "pid": os.getpid(),
            "epoch": trainer.current_epoch,
            "since_fit_start_s": time.perf_counter() - self._t0,
            "module_device": str(pl_module.device),
            "rollout": dict(rollout.last_metrics) if rollout is not None else None,
            **cuda_memory(),
        }
        if "jax" in sys.modules:
            record.update(jax_memory())
        with open(self.out, "a") as f:
            f.write(json.dumps(record, default=str) + "\n")
