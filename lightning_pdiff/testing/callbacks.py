"""A Lightning callback for tests of what an interrupted fit does: it raises ``KeyboardInterrupt`` where Ctrl-C
would (Python raises it in the main thread when SIGINT arrives), so Lightning's own handling runs as it would."""

from __future__ import annotations

from typing import Any

import lightning as L
from lightning.pytorch.callbacks import Callback


class InterruptAtEpoch(Callback):
    """Raise ``KeyboardInterrupt`` at the start of training epoch ``epoch``.

    Args:
        epoch: The epoch (0-based) whose start is interrupted.
    """

    def __init__(self, epoch: int = 1) -> None:
        self.epoch = epoch

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        if trainer.current_epoch == self.epoch:
            raise KeyboardInterrupt
