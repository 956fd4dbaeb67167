"""Noise schedules and samplers for latent diffusion: DDPM training noise; DDPM, DDIM and DPM-Solver++(2M)
sampling.

Each scheduler is a standalone object whose schedule tensors are built in ``__init__`` from its own arguments, so
changing the schedule in a config changes the model (the research code computed them at import time). Timesteps
are 0-based: ``t = 0`` is the least noisy step and ``t = num_train_steps - 1`` the noisiest, and
``alphas_cumprod[t] = prod_{i <= t} (1 - betas[i])``.

The samplers share one interface (``set_timesteps``, then ``step`` once per timestep, noisiest first), so
:func:`sample_loop` runs any of them over any denoiser.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Literal

import torch

BetaSchedule = Literal["linear", "cosine"]
PredictionType = Literal["epsilon", "sample", "v_prediction"]

#: A denoiser maps ``(x_t (B, ...), t (B,) long)`` to the model output of the scheduler's prediction type.
Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def make_betas(
    schedule: BetaSchedule,
    num_train_steps: int,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
    cosine_offset: float = 0.008,
    max_beta: float = 0.999,
) -> torch.Tensor:
    """Per-step noise variances ``betas``, float64.

    Args:
        schedule: ``"linear"`` (evenly spaced from ``beta_start`` to ``beta_end``) or ``"cosine"`` (Nichol and
            Dhariwal: ``alpha_bar(s) = cos^2((s + offset) / (1 + offset) * pi / 2)`` for ``s = t / T``).
        num_train_steps: ``T``.
        beta_start: First beta of the linear schedule.
        beta_end: Last beta of the linear schedule.
        cosine_offset: The cosine schedule's small offset, which keeps the first betas from being ~0.
        max_beta: Cap on the cosine betas (the last ones tend to 1, where ``alpha_bar`` reaches 0).

    Returns:
        ``(T,)`` betas in ``(0, 1)``.
    """
    if num_train_steps < 1:
        raise ValueError(f"num_train_steps must be positive, got {num_train_steps}")
    if schedule == "linear":
        if not 0.0 < beta_start <= beta_end < 1.0:
            raise ValueError(f"linear schedule needs 0 < beta_start <= beta_end < 1, got {beta_start}, {beta_end}")
        return torch.linspace(beta_start, beta_end, num_train_steps, dtype=torch.float64)
    if schedule == "cosine":
        s = torch.arange(num_train_steps + 1, dtype=torch.float64) / num_train_steps
        alpha_bar = torch.cos((s + cosine_offset) / (1.0 + cosine_offset) * math.pi / 2) ** 2
        return (1.0 - alpha_bar[1:] / alpha_bar[:-1]).clamp(max=max_beta)
    raise ValueError(f"unknown beta schedule {schedule!r} (expected 'linear' or 'cosine')")


@dataclasses.dataclass
class SchedulerOutput:
    """Result of one sampling step.

    Attributes:
        prev_sample: ``x_{t_prev}``, same shape as the input sample.
        pred_original_sample: The step's estimate of the clean sample ``x_0``.
    """

    prev_sample: torch.Tensor
    pred_original_sample: torch.Tensor


def _gather(values: torch.Tensor, timesteps: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``values[timesteps]`` shaped ``(B, 1, ..., 1)`` to broadcast against ``like`` (B, ...)."""
    out = values.to(like.device)[timesteps.to(like.device).long()].to(like.dtype)
    return out.reshape(-1, *([1] * (like.dim() - 1)))


def _randn_like(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Standard normal noise shaped like ``x``; drawn on the generator's device so a seed means the same noise on
    every device."""
    if generator is None:
        return torch.randn_like(x)
    return torch.randn(x.shape, generator=generator, device=generator.device, dtype=x.dtype).to(x.device)


class NoiseSchedule:
    """The forward (noising) process shared by the samplers.

    Args:
        num_train_steps: ``T``, the number of diffusion steps the model is trained on (paper: 600).
        beta_schedule: ``"cosine"`` (paper) or ``"linear"``.
        beta_start: First beta of the linear schedule.
        beta_end: Last beta of the linear schedule.
        prediction_type: What the network predicts: the noise (``"epsilon"``, paper), the clean sample
            (``"sample"``) or the velocity ``sqrt(a) * eps - sqrt(1 - a) * x_0`` (``"v_prediction"``).

    Attributes:
        betas: ``(T,)`` float32.
        alphas: ``(T,)`` ``1 - betas``.
        alphas_cumprod: ``(T,)`` ``alpha_bar_t``, decreasing from ~1 to ~0.
    """

    def __init__(
        self,
        num_train_steps: int = 600,
        beta_schedule: BetaSchedule = "cosine",
        beta_start: float = 1e-4,
        beta_end: float = 0.02,
        prediction_type: PredictionType = "epsilon",
    ) -> None:
        if prediction_type not in ("epsilon", "sample", "v_prediction"):
            raise ValueError(f"unknown prediction_type {prediction_type!r}")
        self.num_train_steps = num_train_steps
        self.beta_schedule = beta_schedule
        self.beta_start = beta_start
        self.beta_end = beta_end
        self.prediction_type: PredictionType = prediction_type
        betas = make_betas(beta_schedule, num_train_steps, beta_start, beta_end)
        # Products in float64, stored in float32: 600 small factors lose digits in float32.
        self.betas = betas.float()
        self.alphas = (1.0 - betas).float()
        self.alphas_cumprod = torch.cumprod(1.0 - betas, 0).float()
        # Until set_timesteps says otherwise, a sampling loop visits every training step.
        self.set_timesteps(num_train_steps)

    # ------------------------------------------------------------------ training
    def add_noise(self, original: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """Sample ``q(x_t | x_0)``: ``sqrt(alpha_bar_t) * x_0 + sqrt(1 - alpha_bar_t) * noise``.

        Args:
            original: ``(B, ...)`` clean samples ``x_0``.
            noise: ``(B, ...)`` standard normal noise.
            timesteps: ``(B,)`` integer steps in ``[0, T)``.

        Returns:
            ``(B, ...)`` noisy samples ``x_t``.
        """
        ab = _gather(self.alphas_cumprod, timesteps, original)
        return ab.sqrt() * original + (1.0 - ab).sqrt() * noise

    def training_target(self, original: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """What the network should output for ``add_noise(original, noise, timesteps)``, per ``prediction_type``."""
        if self.prediction_type == "epsilon":
            return noise
        if self.prediction_type == "sample":
            return original
        ab = _gather(self.alphas_cumprod, timesteps, original)
        return ab.sqrt() * noise - (1.0 - ab).sqrt() * original

    def sample_timesteps(
        self, batch_size: int, device: torch.device | str = "cpu", generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """``(batch_size,)`` training steps drawn uniformly from ``[0, T)``."""
        gen_device = generator.device if generator is not None else device
        t = torch.randint(0, self.num_train_steps, (batch_size,), generator=generator, device=gen_device)
        return t.to(device)

    # ------------------------------------------------------------------ sampling helpers
    def _prediction_coefficients(self, alpha_bar: float) -> tuple[float, float, float, float]:
        """``(p, q, r, u)`` with ``x_0 = p * sample + q * output`` and ``eps = r * sample + u * output`` at a step
        with ``alpha_bar``: every prediction type is linear in the sample and the model output."""
        a, s = math.sqrt(alpha_bar), math.sqrt(1.0 - alpha_bar)
        if self.prediction_type == "epsilon":
            return 1.0 / a, -s / a, 0.0, 1.0
        if self.prediction_type == "sample":
            return 0.0, 1.0, 1.0 / s, -a / s
        return a, -s, s, a

    def _split_prediction(
        self, model_output: torch.Tensor, sample: torch.Tensor, alpha_bar: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x_0 estimate, epsilon estimate)`` from the model output at a step with ``alpha_bar``."""
        p, q, r, u = self._prediction_coefficients(alpha_bar)
        return p * sample + q * model_output, r * sample + u * model_output

    def _take_step(
        self,
        coefficients: tuple[float, float, float],
        model_output: torch.Tensor,
        timestep: int,
        sample: torch.Tensor,
        generator: torch.Generator | None,
    ) -> SchedulerOutput:
        """A sampler's step from its :meth:`step_coefficients` ``(c_sample, c_output, noise_std)``:
        ``c_sample * sample + c_output * model_output + noise_std * N(0, I)``."""
        c_sample, c_out, std = coefficients
        prev = c_sample * sample + c_out * model_output
        if std > 0:
            prev = prev + std * _randn_like(sample, generator)
        x0, _ = self._split_prediction(model_output, sample, self._alpha_bars(timestep)[0])
        return SchedulerOutput(prev, x0)

    #: Where the visited steps sit: ``"leading"`` ends at step 0 (the paper's DDIM), ``"trailing"`` starts at the
    #: noisiest step ``T - 1``, which matters with few steps (pure noise is only ``x_t`` for ``t`` near ``T``).
    timestep_spacing: Literal["leading", "trailing"] = "leading"

    def set_timesteps(self, num_inference_steps: int) -> None:
        """Choose the steps a sampling loop visits, noisiest first, ``k = T // n`` apart: ``(n - 1) * k, ..., k,
        0`` (leading spacing) or ``T - 1, ..., k - 1`` (trailing: the same grid shifted by ``k - 1``).

        They land in ``self.timesteps`` (a ``(n,)`` long tensor); each ``step`` then moves ``k`` training steps,
        the last one to the clean sample.
        """
        if not 1 <= num_inference_steps <= self.num_train_steps:
            raise ValueError(
                f"num_inference_steps must be in [1, {self.num_train_steps}], got {num_inference_steps}"
            )
        self.step_ratio = self.num_train_steps // num_inference_steps
        self.timesteps = torch.arange(num_inference_steps - 1, -1, -1) * self.step_ratio
        if self.timestep_spacing == "trailing":
            self.timesteps = self.timesteps + (self.step_ratio - 1)

    def _alpha_bars(self, timestep: int) -> tuple[float, float]:
        """``alpha_bar`` at ``timestep`` and at the step before it in the current sampling grid (1 past the end)."""
        if not 0 <= timestep < self.num_train_steps:
            raise ValueError(f"timestep {timestep} outside [0, {self.num_train_steps})")
        prev = timestep - self.step_ratio
        ab_t = float(self.alphas_cumprod[timestep])
        ab_prev = float(self.alphas_cumprod[prev]) if prev >= 0 else 1.0
        return ab_t, ab_prev

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_train_steps={self.num_train_steps}, beta_schedule={self.beta_schedule!r}, "
            f"prediction_type={self.prediction_type!r})"
        )


class DDPMScheduler(NoiseSchedule):
    """Ancestral sampling of the DDPM reverse process, with the posterior variance ``beta_tilde`` ("fixed small").

    With fewer inference steps than training steps the same posterior is taken between the visited steps.
    Arguments as :class:`NoiseSchedule`.
    """

    def step_coefficients(self, timestep: int) -> tuple[float, float, float]:
        """The posterior mean ``coef_x0 * x_0 + coef_xt * x_t`` as a combination of the sample and the model
        output, and the posterior std (zero at the last step)."""
        ab_t, ab_prev = self._alpha_bars(timestep)
        p, q, _, _ = self._prediction_coefficients(ab_t)
        beta = 1.0 - ab_t / ab_prev
        coef_x0 = math.sqrt(ab_prev) * beta / (1.0 - ab_t)
        coef_xt = math.sqrt(1.0 - beta) * (1.0 - ab_prev) / (1.0 - ab_t)
        std = 0.0 if timestep - self.step_ratio < 0 else math.sqrt((1.0 - ab_prev) / (1.0 - ab_t) * beta)
        return coef_x0 * p + coef_xt, coef_x0 * q, std

    def step(
        self, model_output: torch.Tensor, timestep: int, sample: torch.Tensor, generator: torch.Generator | None = None
    ) -> SchedulerOutput:
        """One reverse step from ``timestep`` to the previous visited step.

        Args:
            model_output: ``(B, ...)`` network output at ``(sample, timestep)``.
            timestep: Current step (one of ``self.timesteps``).
            sample: ``(B, ...)`` ``x_t``.
            generator: Source of the step's noise.
        """
        t = int(timestep)
        return self._take_step(self.step_coefficients(t), model_output, t, sample, generator)


class DDIMScheduler(NoiseSchedule):
    """DDIM sampling (Song et al.): deterministic for ``eta = 0``, DDPM's ancestral sampler for ``eta = 1``.

    Args:
        num_train_steps: As :class:`NoiseSchedule` (paper: 600).
        beta_schedule: As :class:`NoiseSchedule` (paper: cosine).
        beta_start: As :class:`NoiseSchedule`.
        beta_end: As :class:`NoiseSchedule`.
        prediction_type: As :class:`NoiseSchedule` (paper: epsilon).
        eta: Scale of the fresh noise per step, in ``[0, 1]`` (paper: 0).
    """

    def __init__(
        self,
        num_train_steps: int = 600,
        beta_schedule: BetaSchedule = "cosine",
        beta_start: float = 1e-4,
        beta_end: float = 0.02,
        prediction_type: PredictionType = "epsilon",
        eta: float = 0.0,
    ) -> None:
        super().__init__(num_train_steps, beta_schedule, beta_start, beta_end, prediction_type)
        if not 0.0 <= eta <= 1.0:
            raise ValueError(f"eta must be in [0, 1], got {eta}")
        self.eta = eta

    def step_coefficients(self, timestep: int, eta: float | None = None) -> tuple[float, float, float]:
        """``prev = sqrt(ab_prev) * x_0 + sqrt(1 - ab_prev - sigma^2) * eps + sigma * z`` as a combination of the
        sample and the model output; ``eta`` overrides the constructor's."""
        eta = self.eta if eta is None else eta
        ab_t, ab_prev = self._alpha_bars(timestep)
        p, q, r, u = self._prediction_coefficients(ab_t)
        var = (1.0 - ab_prev) / (1.0 - ab_t) * (1.0 - ab_t / ab_prev)
        sigma = eta * math.sqrt(max(var, 0.0))
        c_x0, c_eps = math.sqrt(ab_prev), math.sqrt(max(1.0 - ab_prev - sigma**2, 0.0))
        return c_x0 * p + c_eps * r, c_x0 * q + c_eps * u, sigma

    def step(
        self,
        model_output: torch.Tensor,
        timestep: int,
        sample: torch.Tensor,
        generator: torch.Generator | None = None,
        eta: float | None = None,
    ) -> SchedulerOutput:
        """One DDIM step from ``timestep`` to the previous visited step.

        Args:
            model_output: ``(B, ...)`` network output at ``(sample, timestep)``.
            timestep: Current step (one of ``self.timesteps``).
            sample: ``(B, ...)`` ``x_t``.
            generator: Source of the step's noise (unused when ``eta == 0``).
            eta: Overrides the constructor's ``eta`` for this step.
        """
        t = int(timestep)
        return self._take_step(self.step_coefficients(t, eta), model_output, t, sample, generator)


class DPMSolverScheduler(NoiseSchedule):
    """DPM-Solver++(2M) (Lu et al., 2022): a deterministic second-order multistep solver of the diffusion ODE in
    the data (clean-sample) parametrisation, so it suits every prediction type, ``"sample"`` models best.

    With ``lambda = log(sqrt(ab) / sqrt(1 - ab))`` and ``h`` the step in ``lambda``, each step moves
    ``x <- (sigma_next / sigma) * x + alpha_next * (1 - exp(-h)) * D``, where ``D`` extrapolates the last two
    clean-sample estimates (``D = x_0`` on the first step, which is then DDIM's step, and on the last, which
    lands on the clean sample). The visited steps are evenly spaced in ``lambda`` from ``T - 1`` to ``0``:
    evenly spaced *steps* put one huge ``lambda`` jump at the start of a cosine schedule (``alpha_bar`` is 7e-9
    at step 599 and 0.023 at step 540), which costs accuracy when there are few steps.
    Arguments as :class:`NoiseSchedule`.
    """

    #: The noisy end of the log-SNR grid. Below it a cosine schedule's steps are all but pure noise
    #: (``alpha_bar`` < 1e-4 at ``log-SNR < -4.6``); the first step still starts at ``T - 1``.
    min_log_snr: float = -3.0

    def set_timesteps(self, num_inference_steps: int) -> None:
        """Visit ``n`` steps, noisiest (``T - 1``) first, the rest evenly spaced in log-SNR from
        :attr:`min_log_snr` to step 0."""
        if not 1 <= num_inference_steps <= self.num_train_steps:
            raise ValueError(
                f"num_inference_steps must be in [1, {self.num_train_steps}], got {num_inference_steps}"
            )
        ab = self.alphas_cumprod.double()
        lam = 0.5 * torch.log(ab / (1.0 - ab))  # decreasing in t
        lam_min = max(float(lam[-1]), self.min_log_snr)
        targets = torch.linspace(lam_min, float(lam[0]), num_inference_steps, dtype=torch.float64)
        targets[0] = float(lam[-1])  # always start from pure noise, at step T - 1
        n = num_inference_steps
        steps: list[int] = []
        for i, target in enumerate(targets.tolist()):
            t = int(torch.argmin((lam - target).abs()))
            # Strictly decreasing, with room left for the steps still to come (where the log-SNR grid is finer
            # than the schedule's, as near both ends with many steps, neighbouring steps are taken instead).
            upper = steps[-1] - 1 if steps else self.num_train_steps - 1
            steps.append(min(max(t, n - 1 - i), upper))
        self.timesteps = torch.tensor(steps, dtype=torch.long)
        self.step_ratio = max(1, self.num_train_steps // num_inference_steps)

    def multistep_plan(self) -> list[tuple[int, float, float, float, float, float]]:
        """Per visited step ``(t, p, q, a, b, c)``: ``x_0 = p * x + q * output`` and the next sample
        ``a * x + b * x_0 + c * previous x_0`` (``c = 0`` on first-order steps)."""
        steps = self.timesteps.tolist()
        ab_all = self.alphas_cumprod.double()
        plan = []
        h_prev = None
        for i, t in enumerate(steps):
            ab_t = float(ab_all[t])
            ab_next = float(ab_all[steps[i + 1]]) if i + 1 < len(steps) else 1.0
            p, q, _, _ = self._prediction_coefficients(ab_t)
            if ab_next >= 1.0:
                plan.append((int(t), p, q, 0.0, 1.0, 0.0))  # the last step: the clean-sample estimate itself
                continue
            lam_t = 0.5 * math.log(ab_t / (1.0 - ab_t))
            lam_next = 0.5 * math.log(ab_next / (1.0 - ab_next))
            h = lam_next - lam_t
            a = math.sqrt((1.0 - ab_next) / (1.0 - ab_t))
            b = math.sqrt(ab_next) * (1.0 - math.exp(-h))
            if h_prev is None:
                plan.append((int(t), p, q, a, b, 0.0))
            else:
                r = h_prev / h
                plan.append((int(t), p, q, a, b * (1.0 + 0.5 / r), -b * 0.5 / r))
            h_prev = h
        return plan


Sampler = DDPMScheduler | DDIMScheduler | DPMSolverScheduler


def sample_loop(
    scheduler: Sampler,
    denoiser: Denoiser,
    noise: torch.Tensor,
    num_inference_steps: int,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Run a sampler from pure noise to a clean sample.

    Args:
        scheduler: A :class:`DDIMScheduler` or :class:`DDPMScheduler`; its ``set_timesteps`` is called here.
        denoiser: ``(x_t, t (B,)) -> model output`` of the scheduler's prediction type.
        noise: ``(B, ...)`` the starting sample at the noisiest visited step.
        num_inference_steps: Number of denoiser calls.
        generator: Source of the per-step noise of stochastic samplers.

    Returns:
        ``(B, ...)`` samples ``x_0``.
    """
    scheduler.set_timesteps(num_inference_steps)
    if isinstance(scheduler, DPMSolverScheduler):
        return _multistep_loop(scheduler, denoiser, noise)
    # Everything but the denoiser call is fixed before the loop: each step is then two tensor ops (and a draw of
    # noise for stochastic samplers), with the per-step coefficients of ``scheduler.step``.
    plan = [
        (torch.full((noise.shape[0],), t, dtype=torch.long, device=noise.device), *scheduler.step_coefficients(t))
        for t in scheduler.timesteps.tolist()
    ]
    x = noise
    for t_batch, c_sample, c_out, std in plan:
        out = denoiser(x, t_batch)
        x = torch.mul(x, c_sample).add_(out, alpha=c_out)
        if std > 0:
            x.add_(_randn_like(x, generator), alpha=std)
    return x


def _multistep_loop(scheduler: DPMSolverScheduler, denoiser: Denoiser, noise: torch.Tensor) -> torch.Tensor:
    """:func:`sample_loop` for :class:`DPMSolverScheduler` (its timesteps already set)."""
    x, x0_prev = noise, None
    b = noise.shape[0]
    for t, p, q, a, c_x0, c_prev in scheduler.multistep_plan():
        out = denoiser(x, torch.full((b,), t, dtype=torch.long, device=noise.device))
        x0 = torch.mul(x, p).add_(out, alpha=q) if p else out * q
        x = torch.mul(x, a).add_(x0, alpha=c_x0) if a else x0 * c_x0
        if c_prev and x0_prev is not None:
            x.add_(x0_prev, alpha=c_prev)
        x0_prev = x0
    return x
