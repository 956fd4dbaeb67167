"""What an interrupted ``pdiff fit`` kept: its latest checkpoint, for the line :mod:`lightning_pdiff.cli.interrupt`
prints (``kept the checkpoint runs/x/checkpoints/last.ckpt (epoch 40); to go on, run the same command with
--ckpt_path last``).

Kept apart from :mod:`.interrupt` because it imports Lightning, which ``pdiff --help`` must not load.
"""

from __future__ import annotations

from typing import Any

import lightning as L
from lightning.pytorch.callbacks import Callback

from lightning_pdiff.cli import interrupt


def last_checkpoint(trainer: L.Trainer) -> str | None:
    """The ``last.ckpt`` a fit has written (``None`` before the first one). The configs keep it in a ModelCheckpoint of
    its own (Lightning writes ``last.ckpt`` only when that callback saves, so a monitored callback's would be its
    best epoch)."""
    paths = [cb.last_model_path for cb in trainer.checkpoint_callbacks if getattr(cb, "last_model_path", "")]
    return paths[-1] if paths else None


class FitInterruptNote(Callback):
    """Notes, for the running ``pdiff`` command, the ``last.ckpt`` a fit has written and its epoch (under
    :data:`~lightning_pdiff.cli.interrupt.FIT_KEY`), and that ``--ckpt_path last`` goes on from it."""

    def __init__(self) -> None:
        self.epoch: int | None = None  # of the latest checkpoint written or resumed from

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        progress = interrupt.current()
        progress.keep(lambda: self.describe(trainer), key=interrupt.FIT_KEY)
        progress.go_on(lambda: f"run {progress.command} with --ckpt_path last" if last_checkpoint(trainer) else None,
                       default=True)

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        self.epoch = checkpoint.get("epoch")

    def on_load_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        self.epoch = checkpoint.get("epoch")

    def describe(self, trainer: L.Trainer) -> str | None:
        path = last_checkpoint(trainer)
        if path is None:
            return None
        epoch = f" (epoch {self.epoch})" if self.epoch is not None else ""
        return f"the checkpoint {path}{epoch}"
