"""``pdiff distill``'s progress lines: the stage (k of n), what it trains, its steps, and its time so far and left.

One line when a stage starts, one about every ``min_seconds`` while it trains and one when it ends::

    stage 2 of 4 (vae/2_action10): step 1,200 of 3,900, 4m10s so far, about 9m23s left in the stage, 41m in all

The time left is the steps left over the steps per second this process has trained at in the stage; for the
stages after it, at the same rate. Beside a progress bar (a terminal) the lines are written through the bar's
``tqdm.write``, so the bar stays whole; in a log they come with :class:`~lightning_pdiff.cli.progress.PlainProgress`'s.
Kept apart from :mod:`.distill` because it imports Lightning, which ``pdiff --help`` must not load.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import Callback, TQDMProgressBar


def duration(seconds: float) -> str:
    """``1h02m``, ``4m10s``, ``12s``."""
    s = max(0, int(round(seconds)))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class StageProgress(Callback):
    """Progress lines of one stage of ``pdiff distill``.

    Args:
        index: The stage's 1-based position.
        count: The plan's number of stages.
        name: The stage's run folder name.
        steps: Its step budget.
        later_steps: The steps of the stages after it (for the time left in all).
        seconds_before: Time this stage trained in earlier runs (a resumed stage).
        on_checkpoint: Called with the stage's time so far after every checkpoint it writes (the state file).
        min_seconds: At least this many seconds between two lines while it trains.
        stream: Where to print (default ``sys.stdout``).
    """

    def __init__(self, index: int, count: int, name: str, steps: int, later_steps: int = 0,
                 seconds_before: float = 0.0, on_checkpoint: Callable[[float], None] | None = None,
                 min_seconds: float = 60.0, stream: Any = None) -> None:
        self.index, self.count, self.name = index, count, name
        self.steps, self.later_steps = int(steps), int(later_steps)
        self.seconds_before = float(seconds_before)
        self.on_checkpoint = on_checkpoint
        self.min_seconds = float(min_seconds)
        self.stream = stream
        self._start = time.monotonic()
        self._start_step = 0
        self._last_print = 0.0

    # ------------------------------------------------------------------ timing
    def seconds(self) -> float:
        """The stage's training time so far, earlier runs included."""
        return self.seconds_before + time.monotonic() - self._start

    def line(self, step: int) -> str:
        """The progress line at global step ``step``."""
        done = step - self._start_step
        text = (f"stage {self.index} of {self.count} ({self.name}): step {step:,} of {self.steps:,}, "
                f"{duration(self.seconds())} so far")
        if done > 0:
            per_step = (time.monotonic() - self._start) / done
            left = max(0, self.steps - step) * per_step
            text += f", about {duration(left)} left in the stage"
            if self.later_steps:
                text += f", {duration(left + self.later_steps * per_step)} in all"
        return text

    # ------------------------------------------------------------------ hooks
    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._start = self._last_print = time.monotonic()
        self._start_step = trainer.global_step

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        now = time.monotonic()
        if now - self._last_print >= self.min_seconds and trainer.is_global_zero:
            self._last_print = now
            self._print(trainer, self.line(trainer.global_step))

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        if self.on_checkpoint is not None and trainer.is_global_zero:
            self.on_checkpoint(self.seconds())

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero:
            self._print(trainer, f"stage {self.index} of {self.count} ({self.name}) trained: step "
                        f"{trainer.global_step:,} of {self.steps:,}, {duration(self.seconds())}")

    def _print(self, trainer: L.Trainer, text: str) -> None:
        bar = next((cb for cb in trainer.callbacks if isinstance(cb, TQDMProgressBar)), None)
        if bar is not None and bar.is_enabled and self.stream is None:
            from tqdm import tqdm

            tqdm.write(text, file=sys.stdout)
        else:
            print(text, file=self.stream or sys.stdout, flush=True)
