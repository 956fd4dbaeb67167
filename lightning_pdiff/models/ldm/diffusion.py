"""The diffusion engine: :class:`LatentDiffusion` joins the UNet to a conditioner and a noise schedule, with the
training loss and classifier-free-guided sampling (DDIM or DPM-Solver++(2M), through
:class:`~lightning_pdiff.models.ldm.sampling.SamplingUNet`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from lightning_pdiff.diffusion.schedulers import DDIMScheduler, DPMSolverScheduler, NoiseSchedule, sample_loop
from lightning_pdiff.models.ldm.conditioners import Condition, Conditioner
from lightning_pdiff.models.ldm.sampling import SamplingUNet, dropout_active
from lightning_pdiff.models.ldm.unet import ConditionalUNet

#: The samplers :meth:`LatentDiffusion.sample` offers.
SamplerKind = Literal["ddim", "dpm_solver"]


class LatentDiffusion(nn.Module):
    """A conditional diffusion model over latents: network, conditioner and noise schedule, with the training loss
    and classifier-free-guided sampling (DDIM or DPM-Solver++(2M)).

    Args:
        unet: The denoising network.
        conditioner: Turns raw conditions into condition tokens; owns the null condition.
        schedule: The training noise schedule (its arguments also define the sampler's).
        cond_dropout: Share of training conditions replaced by the null condition. Zero leaves the null condition
            untrained, and guidance is then refused.
    """

    def __init__(
        self, unet: ConditionalUNet, conditioner: Conditioner, schedule: NoiseSchedule, cond_dropout: float = 0.1
    ) -> None:
        super().__init__()
        if not 0.0 <= cond_dropout < 1.0:
            raise ValueError(f"cond_dropout must be in [0, 1), got {cond_dropout}")
        self.unet = unet
        self.conditioner = conditioner
        self.schedule = schedule
        self.cond_dropout = cond_dropout
        if cond_dropout == 0:
            # Never swapped in, the null condition gets no gradient: held fixed, as DDP needs a gradient of every
            # trainable parameter in every step.
            conditioner.null_token.requires_grad_(False)
        # Counts optimisation passes that trained the null condition; saved, so a checkpoint knows whether
        # guidance means anything.
        self.register_buffer("null_condition_updates", torch.zeros((), dtype=torch.long))

    null_condition_updates: torch.Tensor

    @property
    def null_condition_trained(self) -> bool:
        return bool(self.null_condition_updates > 0)

    def loss(
        self, latents: torch.Tensor, conditions: torch.Tensor | Sequence[str], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Denoising loss of a batch: MSE between the network output and the schedule's target at random steps.

        In training mode a ``cond_dropout`` share of the conditions is replaced by the null condition.

        Args:
            latents: ``(B, C, H, W)`` clean, scaled latents.
            conditions: Raw conditions for the conditioner (``(B, k)`` measures or ``B`` texts).
            generator: Source of the steps, noise and dropout (a validation pass passes a seeded one).

        Returns:
            Scalar loss.
        """
        b = latents.shape[0]
        cond = self.conditioner(conditions)
        if cond.batch_size != b:
            raise ValueError(f"{cond.batch_size} conditions for {b} latents")
        if self.training and self.cond_dropout > 0:
            dropped = _rand(b, latents, generator) < self.cond_dropout
            cond = self.conditioner.drop(cond, dropped)
            self.null_condition_updates += dropped.any().long()  # a tensor op: no device sync
        t = self.schedule.sample_timesteps(b, latents.device, generator)
        noise = _randn(latents, generator)
        noisy = self.schedule.add_noise(latents, noise, t)
        target = self.schedule.training_target(latents, noise, t)
        return F.mse_loss(self.unet(noisy, t, cond), target)

    def sampler(self, eta: float = 0.0, kind: SamplerKind = "ddim") -> DDIMScheduler | DPMSolverScheduler:
        """A sampler over this model's training schedule: DDIM (``eta`` its noise) or DPM-Solver++(2M)."""
        s = self.schedule
        if kind == "dpm_solver":
            if eta != 0.0:
                raise ValueError(f"the DPM-Solver sampler is deterministic; eta={eta} applies to DDIM only")
            return DPMSolverScheduler(s.num_train_steps, s.beta_schedule, s.beta_start, s.beta_end, s.prediction_type)
        if kind != "ddim":
            raise ValueError(f"unknown sampler {kind!r} (expected 'ddim' or 'dpm_solver')")
        return DDIMScheduler(s.num_train_steps, s.beta_schedule, s.beta_start, s.beta_end, s.prediction_type, eta)

    @torch.no_grad()
    def sample(
        self,
        conditions: torch.Tensor | Sequence[str],
        latent_shape: Sequence[int],
        guidance_scale: float = 1.0,
        num_steps: int = 100,
        eta: float = 0.0,
        generator: torch.Generator | None = None,
        fast: bool = True,
        sampler: SamplerKind = "ddim",
    ) -> torch.Tensor:
        """Sample latents with DDIM or DPM-Solver++(2M), optionally with classifier-free guidance.

        With ``guidance_scale = s`` the network output is ``out(null) + s * (out(cond) - out(null))``: 1 is plain
        conditional sampling (one pass per step), larger values push samples towards the condition (two passes per
        step, batched together).

        Args:
            conditions: ``B`` raw conditions.
            latent_shape: ``(C, H, W)``.
            guidance_scale: Classifier-free guidance scale.
            num_steps: DDIM steps (paper: 100).
            eta: DDIM noise scale (paper: 0, deterministic given the initial noise).
            generator: Source of the initial noise (and of the step noise when ``eta > 0``).
            fast: Evaluate the network through a :class:`SamplingUNet` (the same function, with the per-run
                constants precomputed); False calls the module's forward at every step. Ignored (False) while
                dropout is active.
            sampler: ``"ddim"`` (the paper's) or ``"dpm_solver"`` (DPM-Solver++(2M): as accurate in far fewer
                steps; ``eta`` must be 0).

        Returns:
            ``(B, C, H, W)`` latents in the scaled units the model was trained on.

        Raises:
            RuntimeError: Guidance was asked for but the null condition was never trained.
        """
        if guidance_scale != 1.0 and not self.null_condition_trained:
            raise RuntimeError(
                f"guidance_scale={guidance_scale} needs a trained null condition, but this model never trained one "
                "(train with cond_dropout > 0), so guidance would extrapolate from an untrained output; use "
                "guidance_scale=1"
            )
        cond = self.conditioner(conditions)
        b = cond.batch_size
        device = self.conditioner.device
        if guidance_scale != 1.0:
            cond = Condition.cat([cond, self.conditioner.null(b, cond.tokens.shape[1])])
        scheduler = self.sampler(eta, sampler)
        scheduler.set_timesteps(num_steps)
        if fast and not dropout_active(self.unet):
            net = SamplingUNet(self.unet, cond, scheduler.timesteps.tolist())

            def model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                return net(x, int(t[0]))

        else:

            def model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                return self.unet(x, t[:1], cond)  # every row is at the same step: one time embedding

        def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            if guidance_scale == 1.0:
                return model(x, t)
            out_cond, out_null = model(torch.cat([x, x]), t).chunk(2)
            return out_null + guidance_scale * (out_cond - out_null)

        noise = _randn(torch.empty(b, *latent_shape, device=device), generator)
        with torch.inference_mode():  # a little less bookkeeping per op than no_grad
            latents = sample_loop(scheduler, denoise, noise, num_steps, generator)
        return latents.clone()  # a normal tensor: callers may modify it in place or use it in autograd


def _rand(n: int, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    gen_device = generator.device if generator is not None else like.device
    return torch.rand(n, generator=generator, device=gen_device).to(like.device)


def _randn(like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    gen_device = generator.device if generator is not None else like.device
    return torch.randn(like.shape, generator=generator, device=gen_device, dtype=like.dtype).to(like.device)
