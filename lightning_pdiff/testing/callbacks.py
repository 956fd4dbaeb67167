"""Lightning callbacks for tests of what an interrupted fit does: one raises ``KeyboardInterrupt`` where Ctrl-C
would (Python raises it in the main thread when SIGINT arrives), so Lightning's own handling runs as it would; one
says when a fit is inside its training loop and waits there for a real SIGTERM; one waits there to be killed."""

from __future__ import annotations

import time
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


class WaitForSigterm(Callback):
    """At the end of training batch ``batch`` of epoch ``epoch``, print ``marker`` and wait until the trainer has
    received SIGTERM: a test sends the signal once it reads the marker, so it lands inside the training loop.

    Args:
        epoch: The epoch (0-based).
        batch: The batch (0-based) of that epoch.
        marker: The line printed on stdout.
    """

    def __init__(self, epoch: int = 1, batch: int = 0, marker: str = "waiting for SIGTERM") -> None:
        self.epoch = epoch
        self.batch = batch
        self.marker = marker

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if trainer.current_epoch == self.epoch and batch_idx == self.batch:
            print(self.marker, flush=True)
            while not trainer.received_sigterm:
                time.sleep(0.01)


class HangAtStep(Callback):
    """At the end of optimiser step ``step`` of a fit that did not resume from a checkpoint, print ``marker`` and wait
    until the process is killed: a test kills it there, in the middle of a fit. A resumed fit passes through.

    Args:
        step: The global step (1-based: after that many optimiser steps).
        marker: The line printed on stdout.
    """

    def __init__(self, step: int = 1, marker: str = "waiting to be killed") -> None:
        self.step = step
        self.marker = marker

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if trainer.global_step == self.step and trainer.ckpt_path is None:
            print(self.marker, flush=True)
            while True:
                time.sleep(0.05)
