"""Progress of a fit whose output is not a terminal: plain lines instead of a progress bar.

A progress bar redraws one line with carriage returns; written to a log file or a batch job's output it shows
nothing until the end (Lightning's TQDM bar is silent between epochs when stdout is not a TTY). When
``pdiff fit`` or ``pdiff quickstart`` runs with stdout redirected, :class:`PlainProgress` replaces the bar and
prints one line at most every ``every_n_epochs`` epochs *and* ``min_seconds`` seconds (whichever is rarer), plus
one at the last epoch::

    epoch 40/300  step 520  41.3 steps/s  train/loss 0.0123  rollout/qd_ratio 0.912  rollout/coverage_ratio 0.89

Each line has the epoch, the optimiser steps per second since the previous line, the latest losses and the
latest rollout metrics (those the rollout callback logged last). Only global rank 0 prints.
"""

from __future__ import annotations

import sys
import time
from typing import Any

from lightning.pytorch.callbacks import Callback

#: Rollout metrics shown in a line, in this order, when logged (the rest stay in TensorBoard).
ROLLOUT_KEYS = ("qd_ratio", "coverage_ratio", "reward_ratio", "mean_error_in_measure")


def _value(x: Any) -> float | None:
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


class PlainProgress(Callback):
    """One plain progress line every few epochs or about every ``min_seconds`` seconds, whichever is rarer.

    Args:
        every_n_epochs: At least this many epochs between two lines.
        min_seconds: At least this many seconds between two lines.
        stream: Where to print (default ``sys.stdout``, looked up at print time).
    """

    def __init__(self, every_n_epochs: int = 5, min_seconds: float = 30.0, stream: Any = None) -> None:
        self.every_n_epochs = max(1, int(every_n_epochs))
        self.min_seconds = float(min_seconds)
        self.stream = stream
        self._last_time = 0.0
        self._last_epoch = -1
        self._last_step = 0

    def on_train_start(self, trainer: Any, pl_module: Any) -> None:
        self._last_time = time.monotonic()
        self._last_epoch = trainer.current_epoch - 1
        self._last_step = trainer.global_step
        if trainer.is_global_zero:
            budget = f"{trainer.max_epochs} epochs" if _bounded(trainer.max_epochs) else f"{trainer.max_steps} steps"
            self._print(f"fit started: epoch {trainer.current_epoch}, step {trainer.global_step}, {budget}")

    def on_train_epoch_end(self, trainer: Any, pl_module: Any) -> None:
        epoch = trainer.current_epoch
        now = time.monotonic()
        last = _bounded(trainer.max_epochs) and epoch + 1 >= trainer.max_epochs
        due = (epoch - self._last_epoch >= self.every_n_epochs) and (now - self._last_time >= self.min_seconds)
        if not (due or last) or not trainer.is_global_zero:
            return
        rate = (trainer.global_step - self._last_step) / max(now - self._last_time, 1e-9)
        self._print(self.line(trainer, rate))
        self._last_time, self._last_epoch, self._last_step = now, epoch, trainer.global_step

    @staticmethod
    def line(trainer: Any, steps_per_s: float) -> str:
        """The progress line for ``trainer``'s current state."""
        total = f"/{trainer.max_epochs}" if _bounded(trainer.max_epochs) else ""
        steps = "" if _bounded(trainer.max_epochs) or not _bounded(getattr(trainer, "max_steps", None)) \
            else f"/{trainer.max_steps}"
        parts = [f"epoch {trainer.current_epoch + 1}{total}", f"step {trainer.global_step}{steps}",
                 f"{steps_per_s:.1f} steps/s"]
        metrics = trainer.callback_metrics
        for key in sorted(metrics):
            # A loss logged on step and epoch appears as `x`, `x_step` and `x_epoch`: show `x` once.
            duplicate = key.endswith("_step") or (key.endswith("_epoch") and key[: -len("_epoch")] in metrics)
            if "loss" in key and not key.startswith("rollout/") and not duplicate \
                    and (v := _value(metrics[key])) is not None:
                parts.append(f"{key} {v:.4g}")
        for name in ROLLOUT_KEYS:
            if (v := _value(metrics.get(f"rollout/{name}"))) is not None:
                parts.append(f"rollout/{name} {v:.4g}")
        return "  ".join(parts)

    def _print(self, text: str) -> None:
        print(text, file=self.stream or sys.stdout, flush=True)


def _bounded(limit: Any) -> bool:
    """Whether a trainer limit (``max_epochs``, ``max_steps``) is set: Lightning's ``-1`` (and ``None``) mean none."""
    return isinstance(limit, int) and limit > 0


def wants_plain_progress(stream: Any = None) -> bool:
    """Whether a fit writing to ``stream`` (default stdout) should print plain lines: it is not a terminal."""
    stream = stream or sys.stdout
    try:
        return not stream.isatty()
    except (AttributeError, ValueError):
        return True
