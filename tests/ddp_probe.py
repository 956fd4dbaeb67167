"""Test-only callback: what :class:`~lightning_pdiff.callbacks.RolloutEvaluation` computed and logged on this rank, as JSON.

The DDP test adds it on the command line (with ``tests/`` on ``PYTHONPATH``)::

    pdiff fit ... --trainer.callbacks+='{"class_path": "ddp_probe.RolloutProbe", "init_args": {"out_dir": DIR}}'

and compares the files of both ranks and of a single-process run.
"""

from __future__ import annotations

import json
from pathlib import Path

import lightning as L

from lightning_pdiff.callbacks import RolloutEvaluation


class RolloutProbe(L.Callback):
    """After each (non-sanity) validation, write ``<fn>_epoch<E>_rank<R>.json`` into ``out_dir``.

    Each file holds the trainer's position (``fn``, ``rank``, ``world_size``, ``epoch``, ``global_step``), the
    rollout callback's ``last_metrics`` (``computed``) and the ``rollout/*`` values this rank logged (``logged``).

    Args:
        out_dir: Folder for the JSON files (created if missing).
    """

    def __init__(self, out_dir: str) -> None:
        super().__init__()
        self.out_dir = Path(out_dir)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        rollout = next(cb for cb in trainer.callbacks if isinstance(cb, RolloutEvaluation))
        record = {
            "fn": trainer.state.fn.value,
            "rank": trainer.global_rank,
            "world_size": trainer.world_size,
            "epoch": trainer.current_epoch,
            "global_step": trainer.global_step,
            "computed": dict(rollout.last_metrics),
            "logged": {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("rollout/")},
        }
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / f"{record['fn']}_epoch{record['epoch']}_rank{record['rank']}.json"
        path.write_text(json.dumps(record, indent=1))
