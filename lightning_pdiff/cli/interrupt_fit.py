"""What an interrupted ``pdiff fit`` kept: its latest checkpoint, for the line :mod:`lightning_pdiff.cli.interrupt`
prints (``kept the checkpoint runs/x/checkpoints/last.ckpt (epoch 40); to go on, run the same command with
--ckpt_path last``).

On SIGTERM the fit first writes ``last.ckpt`` of its state at that point (:func:`save_last`): Lightning stops it at
the end of a batch, where the state is whole, and the process is going away (a preempted job may not get the
chance to reach its next save). Ctrl-C keeps the ``last.ckpt`` written before: its ``KeyboardInterrupt`` can land in
the middle of an optimiser step.

Kept apart from :mod:`.interrupt` because it imports Lightning, which ``pdiff --help`` must not load.
"""

from __future__ import annotations

from typing import Any

import lightning as L
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.trainer.states import TrainerFn

from lightning_pdiff.cli import interrupt


def last_checkpoint(trainer: L.Trainer) -> str | None:
    """The ``last.ckpt`` a fit has written (``None`` before the first one). The configs keep it in a ModelCheckpoint of
    its own (Lightning writes ``last.ckpt`` only when that callback saves, so a monitored callback's would be its
    best epoch)."""
    paths = [cb.last_model_path for cb in trainer.checkpoint_callbacks if getattr(cb, "last_model_path", "")]
    return paths[-1] if paths else None


def save_last(trainer: L.Trainer) -> str | None:
    """Write ``last.ckpt`` of the fit's state now, through the ModelCheckpoint that keeps it (the last one with
    ``save_last``), unless it already holds this step; its path (``None``: not a running fit, nothing trained yet,
    or no such callback)."""
    if trainer.state.fn != TrainerFn.FITTING or trainer.sanity_checking or trainer.global_step == 0:
        return None
    keepers = [cb for cb in trainer.checkpoint_callbacks if isinstance(cb, ModelCheckpoint) and cb.save_last]
    if not keepers or not keepers[-1].dirpath:
        return None
    cb = keepers[-1]
    if not (cb.last_model_path and cb._last_global_step_saved == trainer.global_step):
        # As Lightning's own ModelCheckpoint.on_exception writes it (with save_on_exception, which would also write
        # a second, top-k checkpoint of every exception).
        cb._save_last_checkpoint(trainer, cb._monitor_candidates(trainer))
    return cb.last_model_path


class FitInterruptNote(Callback):
    """Notes, for the running ``pdiff`` command, the ``last.ckpt`` a fit has written and its epoch (under
    :data:`~lightning_pdiff.cli.interrupt.FIT_KEY`), and that ``--ckpt_path last`` goes on from it; on SIGTERM it
    writes ``last.ckpt`` of the current state first (:func:`save_last`)."""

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

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        if interrupt.terminated(exception):
            save_last(trainer)

    def describe(self, trainer: L.Trainer) -> str | None:
        path = last_checkpoint(trainer)
        if path is None:
            return None
        epoch = f" (epoch {self.epoch})" if self.epoch is not None else ""
        return f"the checkpoint {path}{epoch}"
