"""Learning-rate schedules shared by the VAE and the LDM modules.

A constant rate leaves the weights jittering at the size of the last updates; distillation asks the models to
reproduce every elite exactly, so the configs can decay the rate to a small fraction by the end of training
(``lr_schedule: cosine``). The schedule is stepped once per optimiser step, over the trainer's
``estimated_stepping_batches`` (which follows ``max_epochs``, gradient accumulation and the world size).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal

import torch

if TYPE_CHECKING:
    import lightning as L
    from lightning.pytorch.utilities.types import OptimizerLRScheduler

LRSchedule = Literal["constant", "cosine"]


def cosine_factor(step: int, total_steps: int, warmup_steps: int = 0, final_fraction: float = 0.01) -> float:
    """The rate multiplier at ``step``: linear warm-up over ``warmup_steps``, then a half cosine from 1 down to
    ``final_fraction`` at ``total_steps`` (held there after)."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + math.cos(math.pi * progress))


def with_schedule(
    optimizer: torch.optim.Optimizer,
    schedule: LRSchedule,
    total_steps: int | float,
    warmup_steps: int = 0,
    final_fraction: float = 0.01,
) -> OptimizerLRScheduler:
    """What ``configure_optimizers`` returns: the optimiser alone (``constant``) or with a per-step scheduler.

    Raises:
        ValueError: Unknown schedule, a fraction outside (0, 1], or no finite step count to decay over.
    """
    if schedule == "constant":
        return optimizer
    if schedule != "cosine":
        raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {schedule!r}")
    if not 0.0 < final_fraction <= 1.0:
        raise ValueError(f"lr_final_fraction must be in (0, 1], got {final_fraction}")
    if not math.isfinite(total_steps) or total_steps < 1:
        raise ValueError(
            f"a cosine learning-rate schedule needs a finite number of training steps (got {total_steps}): "
            "set trainer.max_epochs or trainer.max_steps"
        )
    total = int(total_steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: cosine_factor(step, total, warmup_steps, final_fraction)
    )
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}


def scheduled(module: L.LightningModule, optimizer: torch.optim.Optimizer) -> OptimizerLRScheduler:
    """``configure_optimizers``' return value for a module with the ``lr_schedule``, ``lr_warmup_steps`` and
    ``lr_final_fraction`` hyperparameters, decaying over its trainer's steps (only asked for when it decays)."""
    h = module.hparams
    if h.lr_schedule == "constant":
        return optimizer
    return with_schedule(
        optimizer, h.lr_schedule, module.trainer.estimated_stepping_batches, h.lr_warmup_steps, h.lr_final_fraction
    )
