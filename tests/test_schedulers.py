"""Noise schedules and samplers: closed forms, determinism, and sampling loops on exact (oracle) denoisers."""

from __future__ import annotations

import math

import pytest
import torch

from lightning_pdiff.diffusion import (
    DDIMScheduler,
    DDPMScheduler,
    DPMSolverScheduler,
    NoiseSchedule,
    make_betas,
    sample_loop,
)


def _cosine_alpha_bar(s: torch.Tensor, offset: float = 0.008) -> torch.Tensor:
    return torch.cos((s + offset) / (1 + offset) * math.pi / 2) ** 2


def test_cosine_schedule_matches_its_closed_form():
    t_total = 600
    sched = NoiseSchedule(t_total, "cosine")
    t = torch.arange(t_total, dtype=torch.float64)
    expected = _cosine_alpha_bar((t + 1) / t_total) / _cosine_alpha_bar(torch.zeros(()))
    # The last betas are capped at 0.999 (alpha_bar reaches 0 at t = T); before the cap the forms agree.
    capped = make_betas("cosine", t_total) >= 0.999
    assert capped.sum() == 1 and capped[-1]
    torch.testing.assert_close(sched.alphas_cumprod[:-1].double(), expected[:-1], rtol=1e-5, atol=1e-7)
    assert torch.all(sched.alphas_cumprod[1:] < sched.alphas_cumprod[:-1])


def test_linear_schedule_and_constructor_arguments_define_the_tensors():
    lin = NoiseSchedule(100, "linear", beta_start=1e-3, beta_end=0.05)
    assert lin.betas[0].item() == pytest.approx(1e-3) and lin.betas[-1].item() == pytest.approx(0.05)
    expected = torch.cumprod(1 - torch.linspace(1e-3, 0.05, 100, dtype=torch.float64), 0)
    torch.testing.assert_close(lin.alphas_cumprod.double(), expected, rtol=1e-6, atol=0)
    # Two schedulers built with different arguments hold different tensors (none are module-level constants).
    assert NoiseSchedule(1000, "cosine").alphas_cumprod.shape == (1000,)
    assert not torch.allclose(NoiseSchedule(600, "cosine").alphas_cumprod, NoiseSchedule(600, "linear").alphas_cumprod)
    with pytest.raises(ValueError, match="unknown beta schedule"):
        NoiseSchedule(10, "quadratic")  # type: ignore[arg-type]


def test_add_noise_matches_the_closed_form_per_row():
    sched = NoiseSchedule(600, "cosine")
    gen = torch.Generator().manual_seed(0)
    x0 = torch.randn(5, 4, 4, 4, generator=gen)
    eps = torch.randn(5, 4, 4, 4, generator=gen)
    t = torch.tensor([0, 1, 150, 420, 599])
    betas = make_betas("cosine", 600)
    for i, ti in enumerate(t.tolist()):
        ab = torch.prod(1 - betas[: ti + 1])
        expected = ab.sqrt() * x0[i].double() + (1 - ab).sqrt() * eps[i].double()
        torch.testing.assert_close(sched.add_noise(x0, eps, t)[i].double(), expected, rtol=0, atol=1e-5)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_training_target_round_trips_through_the_sampler_parametrisation(prediction_type):
    sched = NoiseSchedule(600, "cosine", prediction_type=prediction_type)
    x0, eps = torch.randn(3, 8), torch.randn(3, 8)
    for t in (0, 300, 590):
        tt = torch.full((3,), t)
        x_t = sched.add_noise(x0, eps, tt)
        target = sched.training_target(x0, eps, tt)
        x0_hat, eps_hat = sched._split_prediction(target, x_t, float(sched.alphas_cumprod[t]))
        torch.testing.assert_close(x0_hat, x0, atol=2e-3, rtol=1e-3)
        torch.testing.assert_close(eps_hat, eps, atol=2e-3, rtol=1e-3)


def test_set_timesteps_spacing_and_bounds():
    sched = DDIMScheduler(600)
    sched.set_timesteps(100)
    assert sched.timesteps[0] == 594 and sched.timesteps[-1] == 0
    assert torch.all(sched.timesteps[:-1] - sched.timesteps[1:] == 6)
    with pytest.raises(ValueError):
        sched.set_timesteps(601)
    with pytest.raises(ValueError):
        DDIMScheduler(600, eta=1.5)


def _oracle_point_mass(sched: NoiseSchedule, target: torch.Tensor):
    """Exact model output when every training sample equals ``target``."""

    def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ab = sched.alphas_cumprod[t].view(-1, *([1] * (x.dim() - 1)))
        eps = (x - ab.sqrt() * target) / (1 - ab).sqrt()
        if sched.prediction_type == "epsilon":
            return eps
        if sched.prediction_type == "sample":
            return target.expand_as(x)
        return ab.sqrt() * eps - (1 - ab).sqrt() * target

    return denoise


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
@pytest.mark.parametrize("sampler", ["ddim", "ddim_eta1", "ddpm"])
def test_sampling_a_point_mass_with_its_exact_denoiser_returns_the_point(prediction_type, sampler):
    target = torch.tensor([1.5, -0.5, 0.25, 2.0]).view(1, 4)
    kwargs = dict(num_train_steps=600, beta_schedule="cosine", prediction_type=prediction_type)
    if sampler == "ddpm":
        sched: NoiseSchedule = DDPMScheduler(**kwargs)
    else:
        sched = DDIMScheduler(**kwargs, eta=1.0 if sampler == "ddim_eta1" else 0.0)
    gen = torch.Generator().manual_seed(1)
    noise = torch.randn(16, 4, generator=gen)
    out = sample_loop(sched, _oracle_point_mass(sched, target), noise, 100, generator=gen)
    torch.testing.assert_close(out, target.expand(16, 4), atol=1e-4, rtol=0)


def _oracle_gaussian(sched: NoiseSchedule, mu: float, sigma: float):
    """Exact epsilon prediction E[eps | x_t] when the data are N(mu, sigma^2)."""

    def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ab = sched.alphas_cumprod[t].double().view(-1, 1)
        var_t = ab * sigma**2 + 1 - ab
        return ((1 - ab).sqrt() * (x.double() - ab.sqrt() * mu) / var_t).to(x.dtype)

    return denoise


@pytest.mark.parametrize("eta, steps", [(0.0, 100), (1.0, 600)])
def test_ddim_with_the_exact_gaussian_score_samples_the_gaussian(eta, steps):
    mu, sigma = 0.7, 0.3
    sched = DDIMScheduler(600, "cosine", eta=eta)
    gen = torch.Generator().manual_seed(0)
    out = sample_loop(sched, _oracle_gaussian(sched, mu, sigma), torch.randn(20_000, 1, generator=gen), steps, gen)
    # 20k samples: standard errors 0.002 (mean) and 0.0015 (std). Measured: 100 DDIM steps give mean 0.694 and
    # std 0.295 (the step discretisation shrinks the spread by 2%); 600 ancestral steps 0.697 and 0.297.
    assert out.mean().item() == pytest.approx(mu, abs=0.01)
    assert out.std().item() == pytest.approx(sigma, rel=0.03)


def test_ddim_eta0_is_deterministic_and_depends_only_on_the_initial_noise():
    sched = DDIMScheduler(600, "cosine", eta=0.0)

    def denoiser(x, t):  # any fixed function of (x, t)
        return torch.tanh(x) * (t.float().view(-1, 1) / 600)

    def run(noise_seed: int, step_seed: int) -> torch.Tensor:
        noise = torch.randn(8, 3, generator=torch.Generator().manual_seed(noise_seed))
        return sample_loop(sched, denoiser, noise, 50, generator=torch.Generator().manual_seed(step_seed))

    assert torch.equal(run(0, 0), run(0, 0))
    assert torch.equal(run(0, 0), run(0, 123))  # eta = 0 draws no step noise
    assert not torch.allclose(run(0, 0), run(1, 0))
    stochastic = DDIMScheduler(600, "cosine", eta=1.0)
    a = sample_loop(stochastic, denoiser, torch.zeros(8, 3), 50, torch.Generator().manual_seed(5))
    b = sample_loop(stochastic, denoiser, torch.zeros(8, 3), 50, torch.Generator().manual_seed(5))
    c = sample_loop(stochastic, denoiser, torch.zeros(8, 3), 50, torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.allclose(a, c)


def test_ddpm_step_equals_ddim_step_with_eta_one():
    ddpm, ddim = DDPMScheduler(600, "cosine"), DDIMScheduler(600, "cosine", eta=1.0)
    ddpm.set_timesteps(100)
    ddim.set_timesteps(100)
    x, out = torch.randn(4, 6), torch.randn(4, 6)
    for t in (594, 300, 6):
        a = ddpm.step(out, t, x, generator=torch.Generator().manual_seed(t)).prev_sample
        b = ddim.step(out, t, x, generator=torch.Generator().manual_seed(t)).prev_sample
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("sampler", ["ddim", "ddim_eta1", "ddpm"])
@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_sample_loop_equals_stepping_the_scheduler(sampler, prediction_type):
    """The loop's precomputed per-step coefficients take the same steps, and draw the same noise, as ``step``."""
    kwargs = dict(num_train_steps=600, beta_schedule="cosine", prediction_type=prediction_type)
    sched = DDPMScheduler(**kwargs) if sampler == "ddpm" else DDIMScheduler(**kwargs, eta=float(sampler == "ddim_eta1"))

    def denoiser(x, t):
        return torch.tanh(x) * (1 - t.float().view(-1, 1) / 600)

    noise = torch.randn(6, 3, generator=torch.Generator().manual_seed(0))
    out = sample_loop(sched, denoiser, noise, 30, generator=torch.Generator().manual_seed(1))
    gen, x = torch.Generator().manual_seed(1), noise
    for t in sched.timesteps.tolist():
        x = sched.step(denoiser(x, torch.full((6,), t)), t, x, generator=gen).prev_sample
    torch.testing.assert_close(out, x, atol=1e-5, rtol=1e-5)


def test_step_matches_the_closed_forms():
    """DDIM: sqrt(ab_prev) x0 + sqrt(1 - ab_prev - sigma^2) eps; DDPM: the posterior mean coef_x0 x0 + coef_xt x_t."""
    x, out = torch.randn(4, 5), torch.randn(4, 5)
    ddim, ddpm = DDIMScheduler(600, "cosine"), DDPMScheduler(600, "cosine")
    for sched in (ddim, ddpm):
        sched.set_timesteps(100)
    for t in (594, 300, 6, 0):
        ab_t = ddim.alphas_cumprod[t].double()
        ab_prev = ddim.alphas_cumprod[t - 6].double() if t >= 6 else torch.tensor(1.0, dtype=torch.float64)
        x0 = (x.double() - (1 - ab_t).sqrt() * out.double()) / ab_t.sqrt()
        expected = ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * out.double()
        got = ddim.step(out, t, x).prev_sample.double()
        torch.testing.assert_close(got, expected, atol=1e-4 * (1 + expected.abs().max().item()), rtol=1e-5)
        beta = 1 - ab_t / ab_prev
        mean = ab_prev.sqrt() * beta / (1 - ab_t) * x0 + (1 - beta).sqrt() * (1 - ab_prev) / (1 - ab_t) * x.double()
        if t == 0:  # the last DDPM step adds no noise
            torch.testing.assert_close(ddpm.step(out, t, x).prev_sample.double(), mean, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(ddpm.step(out, t, x).pred_original_sample.double(), x0, atol=1e-3, rtol=1e-4)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_dpm_solver_returns_a_point_mass_exactly(prediction_type):
    target = torch.tensor([1.5, -0.5, 0.25, 2.0]).view(1, 4)
    sched = DPMSolverScheduler(600, "cosine", prediction_type=prediction_type)
    # float64: at step 599 alpha_bar is 7e-9, so an epsilon model's x_0 = (x - s * eps) / sqrt(alpha_bar)
    # multiplies float32 rounding by 1e4.
    target = target.double()
    noise = torch.randn(16, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    for steps in (1, 5, 20):
        out = sample_loop(sched, _oracle_point_mass(sched, target), noise, steps)
        torch.testing.assert_close(out, target.expand(16, 4), atol=1e-3, rtol=0)


def test_dpm_solver_timesteps_start_from_noise_and_end_clean():
    sched = DPMSolverScheduler(600, "cosine")
    for n in (1, 2, 5, 20, 100, 600):
        sched.set_timesteps(n)
        steps = sched.timesteps.tolist()
        assert len(steps) == n and steps[0] == 599 and (n == 1 or steps[-1] == 0)
        assert all(a > b for a, b in zip(steps, steps[1:]))
        assert [row[0] for row in sched.multistep_plan()] == steps


def test_dpm_solver_follows_the_ode_with_far_fewer_steps_than_ddim():
    """Both integrate the same probability-flow ODE; from the same noise, 10 DPM-Solver++(2M) steps land closer
    to the 600-step DDIM solution (the ODE solved finely) than 10 DDIM steps do, and match the target
    distribution's spread (data N(0.7, 0.3^2), exact score)."""
    mu, sigma = 0.7, 0.3
    noise = torch.randn(20_000, 1, generator=torch.Generator().manual_seed(0))
    ddim = DDIMScheduler(600, "cosine")
    dpm = DPMSolverScheduler(600, "cosine")
    fine = sample_loop(ddim, _oracle_gaussian(ddim, mu, sigma), noise, 600)
    coarse_ddim = sample_loop(ddim, _oracle_gaussian(ddim, mu, sigma), noise, 10)
    coarse_dpm = sample_loop(dpm, _oracle_gaussian(dpm, mu, sigma), noise, 10)
    err_ddim = (coarse_ddim - fine).abs().mean().item()
    err_dpm = (coarse_dpm - fine).abs().mean().item()
    # Measured: mean absolute error to the fine solution 0.0082 against DDIM's 0.0496; std 0.312 (DDIM 0.245).
    assert err_dpm < 0.3 * err_ddim, (err_dpm, err_ddim)
    assert coarse_dpm.std().item() == pytest.approx(sigma, rel=0.06)
    assert coarse_dpm.mean().item() == pytest.approx(mu, abs=0.01)
