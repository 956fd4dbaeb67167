"""Noise schedules and samplers (DDPM, DDIM, DPM-Solver++(2M)) for the latent diffusion model; see
:mod:`.schedulers`."""

from lightning_pdiff.diffusion.schedulers import (
    BetaSchedule,
    DDIMScheduler,
    DDPMScheduler,
    Denoiser,
    DPMSolverScheduler,
    NoiseSchedule,
    PredictionType,
    Sampler,
    SchedulerOutput,
    make_betas,
    sample_loop,
)

__all__ = [
    "BetaSchedule",
    "DDIMScheduler",
    "DPMSolverScheduler",
    "DDPMScheduler",
    "Denoiser",
    "NoiseSchedule",
    "PredictionType",
    "Sampler",
    "SchedulerOutput",
    "make_betas",
    "sample_loop",
]
