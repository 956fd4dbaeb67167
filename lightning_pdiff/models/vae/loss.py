"""The VAE objective: parameter reconstruction, obs-normaliser reconstruction, KL and an optional action loss.

The research code's loss was a per-tensor parameter MSE summed over tensors plus the KL term. The paper writes
the reconstruction term as a match of the policies' action distributions; :class:`VAELoss` offers that as the
optional functional term: the action error of decoded against original policies on states drawn from each
policy's own observation normaliser.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from lightning_pdiff.archive.spec import PolicySpec, normalize_obs
from lightning_pdiff.models.vae.torch_model import VAEOutput, obs_log_std, obs_var_from_log_std


@dataclasses.dataclass
class VAELossTerms:
    """Scalar terms of one batch (each a 0-d tensor).

    Attributes:
        loss: ``recon + obs + kl_coef * kl + functional_weight * functional``.
        recon: Per-tensor MSE of the parameters in network units, summed over tensors.
        obs: Normaliser error: squared mean error in units of the original's std plus squared log-std error.
        kl: KL divergence to ``N(0, I)``, summed over latent dimensions, averaged over the batch.
        functional: Squared relative action error of decoded vs original policies on sampled states,
            ``||a_decoded - a_original||^2 / ||a_original||^2`` over the batch (scale-free, so one weight suits
            archives whose actions are small or large).
        action_rel_error: Its square root, ``||a_decoded - a_original|| / ||a_original||``.
    """

    loss: torch.Tensor
    recon: torch.Tensor
    obs: torch.Tensor
    kl: torch.Tensor
    functional: torch.Tensor
    action_rel_error: torch.Tensor

    def as_dict(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def kl_to_standard_normal(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """``KL(N(mean, exp(logvar)) || N(0, I))`` summed over all but the first dim, averaged over it."""
    kl = -0.5 * (1.0 + logvar - mean.square() - logvar.exp())
    return kl.flatten(1).sum(1).mean()


def sample_states(
    obs_mean: torch.Tensor, obs_var: torch.Tensor, num_states: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """States drawn from each policy's observation normaliser, ``N(mean, var)``.

    Args:
        obs_mean: ``(B, obs)``.
        obs_var: ``(B, obs)``.
        num_states: States per policy.
        generator: Optional generator for reproducible draws.

    Returns:
        ``(B, num_states, obs)`` raw (un-normalised) observations.
    """
    b, d = obs_mean.shape
    eps = torch.randn(b, num_states, d, generator=generator, device=obs_mean.device, dtype=obs_mean.dtype)
    return obs_mean.unsqueeze(1) + obs_var.clamp_min(0).sqrt().unsqueeze(1) * eps


def policy_actions(
    spec: PolicySpec, params: torch.Tensor, obs_mean: torch.Tensor, obs_var: torch.Tensor, states: torch.Tensor
) -> torch.Tensor:
    """Mean actions of policies with their own normalisers on raw states.

    Args:
        spec: Policy architecture.
        params: ``(B, P)`` archive units.
        obs_mean: ``(B, obs)``.
        obs_var: ``(B, obs)``.
        states: ``(B, N, obs)`` raw observations.

    Returns:
        ``(B, N, act)`` pre-clipping mean actions.
    """
    return spec.actions(params, normalize_obs(states, obs_mean.unsqueeze(1), obs_var.unsqueeze(1)))


class VAELoss(nn.Module):
    """Loss of the policy VAE.

    Args:
        spec: Policy architecture.
        kl_coef: Weight of the KL term (paper: 1e-6).
        functional_weight: Weight of the action-error term; 0 computes it without gradients, for logging.
        functional_states: States drawn per policy for the action error.
    """

    def __init__(
        self, spec: PolicySpec, kl_coef: float = 1e-6, functional_weight: float = 0.0, functional_states: int = 32
    ) -> None:
        super().__init__()
        if kl_coef < 0 or functional_weight < 0:
            raise ValueError(f"loss weights must be non-negative, got kl_coef={kl_coef}, "
                             f"functional_weight={functional_weight}")
        if functional_states < 1:
            raise ValueError(f"functional_states must be positive, got {functional_states}")
        self.spec = spec
        self.kl_coef = kl_coef
        self.functional_weight = functional_weight
        self.functional_states = functional_states
        # 1 / size of each parameter's tensor: one matvec turns squared errors into a sum of per-tensor means.
        weights = torch.cat([torch.full((t.size,), 1.0 / t.size) for t in spec.tensors])
        self.register_buffer("tensor_weights", weights, persistent=False)

    tensor_weights: torch.Tensor

    def forward(
        self,
        out: VAEOutput,
        params: torch.Tensor,
        decoded_params: torch.Tensor,
        obs_mean: torch.Tensor,
        obs_var: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> VAELossTerms:
        """Loss terms of one batch.

        Args:
            out: The VAE pass over the batch.
            params: ``(B, P)`` original parameters, archive units.
            decoded_params: ``(B, P)`` ``out.params_n`` in archive units (differentiable).
            obs_mean: ``(B, obs)`` original normaliser means.
            obs_var: ``(B, obs)`` original normaliser variances.
            generator: Optional generator for the sampled states.
        """
        recon = ((out.params_n - out.target_n).square() @ self.tensor_weights).mean()
        log_std = obs_log_std(obs_var)
        obs = ((out.obs_mean - obs_mean) * torch.exp(-log_std)).square().mean() + (
            out.obs_log_std - log_std
        ).square().mean()
        kl = kl_to_standard_normal(out.latent_mean, out.latent_logvar)

        states = sample_states(obs_mean, obs_var, self.functional_states, generator)
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.functional_weight > 0):
            original = policy_actions(self.spec, params, obs_mean, obs_var, states)
            decoded = policy_actions(
                self.spec, decoded_params, out.obs_mean, obs_var_from_log_std(out.obs_log_std), states
            )
            functional = (decoded - original).square().sum() / original.detach().square().sum().clamp_min(1e-12)
        action_rel_error = functional.detach().sqrt()

        loss = recon + obs + self.kl_coef * kl
        if self.functional_weight > 0:
            loss = loss + self.functional_weight * functional
        return VAELossTerms(loss, recon, obs, kl, functional, action_rel_error)
