"""What the rest of the package (callbacks, commands) needs from a generative model of policies.

Callbacks and commands talk to a model through a protocol, not through its class:

* :class:`PolicySource` (``make_policies(elites, seed)``): one policy per archive elite. The VAE reconstructs
  the elite, the LDM generates from its measures or label, the PCA baseline projects it. The rollout callback
  and ``pdiff evaluate reconstruct`` score any such source the same way
  (:func:`lightning_pdiff.evaluation.fidelity.rollout_and_score`).
* :class:`PolicyGenerator` (``generate(measures | texts, ...)``): policies for free conditions, not tied to
  elites (composition, sampling).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

#: ``(params (B, P), obs_mean (B, obs), obs_var (B, obs))``: flat PPGA-layout parameters and observation
#: normalisers, in archive units.
Policies = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


@runtime_checkable
class PolicySource(Protocol):
    """Anything that makes one policy per archive elite: the VAE, the LDM, a baseline.

    The rollout callback, the reconstruction report and the tests call only this method.
    """

    def make_policies(self, elites: Mapping[str, Any], seed: int) -> Policies:
        """One policy per elite, in the elites' order.

        Args:
            elites: A batch in the DataModules' format (:func:`lightning_pdiff.data.datamodules.elite_batch`):
                ``params``, ``obs_mean``, ``obs_var``, ``measures``, ``objective``, ``index`` tensors on the
                caller's device, plus ``label`` (a list of str) when the archive has labels.
            seed: Seed of any sampling; the same seed gives the same policies (deterministic sources ignore it).

        Returns:
            :data:`Policies` for the ``m`` elites.
        """
        ...


@dataclasses.dataclass
class GeneratedPolicies:
    """A batch of generated policies in archive units.

    Attributes:
        params: ``(B, P)`` flat parameters in the PPGA layout of the model's
            :class:`~lightning_pdiff.archive.PolicySpec`.
        obs_mean: ``(B, obs_dim)`` observation-normaliser means.
        obs_var: ``(B, obs_dim)`` observation-normaliser variances.
    """

    params: torch.Tensor
    obs_mean: torch.Tensor
    obs_var: torch.Tensor

    def __post_init__(self) -> None:
        b = self.params.shape[0]
        if self.obs_mean.shape[0] != b or self.obs_var.shape != self.obs_mean.shape:
            raise ValueError(
                f"params {tuple(self.params.shape)}, obs_mean {tuple(self.obs_mean.shape)} and obs_var "
                f"{tuple(self.obs_var.shape)} do not describe one batch"
            )

    def __len__(self) -> int:
        return self.params.shape[0]

    def to(self, device: torch.device | str) -> GeneratedPolicies:
        return GeneratedPolicies(self.params.to(device), self.obs_mean.to(device), self.obs_var.to(device))

    def numpy(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(params, obs_mean, obs_var)`` as float32 numpy arrays."""
        params, mean, var = (t.detach().cpu().float().numpy() for t in (self.params, self.obs_mean, self.obs_var))
        return params, mean, var


@runtime_checkable
class PolicyGenerator(Protocol):
    """A model that generates policies for given conditions (measures or text labels)."""

    def generate(
        self,
        measures: torch.Tensor | np.ndarray | None = None,
        texts: Sequence[str] | None = None,
        *,
        guidance_scale: float | None = None,
        num_steps: int | None = None,
        sampler: str | None = None,
        seed: int | None = 0,
    ) -> GeneratedPolicies:
        """One policy per condition.

        Args:
            measures: ``(B, k)`` target measures (measure-conditioned models).
            texts: ``B`` text labels (text-conditioned models).
            guidance_scale: Classifier-free guidance scale (None: the model's default).
            num_steps: Sampling steps (None: the model's default).
            sampler: Diffusion sampler, ``"dpm_solver"`` or ``"ddim"`` (None: the model's default).
            seed: Seed of the sampling noise; the same seed gives the same policies.
        """
        ...
