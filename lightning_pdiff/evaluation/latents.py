"""Latent recall: how precisely a measure-conditioned LDM reproduces the archive's own latents (no rollouts).

For every elite, the model samples a latent conditioned on the elite's measures; it is compared with the VAE's
posterior mean of that elite. Two numbers sum it up:

* ``recall``: the share of samples whose nearest archive latent is the requested elite's own;
* ``median_relative_error``: ``|z_sampled - z_own|`` over the distance from ``z_own`` to the nearest other elite's
  latent (below 0.5: closer to its own elite than to any neighbour's).

A model whose samples land on the wrong elite cannot reconstruct the archive however good its VAE, and this takes
seconds where the rollouts of ``pdiff evaluate reconstruct`` take minutes: use it to compare training settings.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


@torch.no_grad()
def archive_latents(model: Any, archive: Any) -> torch.Tensor:
    """The VAE's posterior means ``(N, C*H*W)`` of every elite, in the VAE's units."""
    return torch.cat([mean.flatten(1) for _, mean in model.encode_rows(archive, np.arange(len(archive)))])


def recall_statistics(sampled: torch.Tensor, own: torch.Tensor) -> dict[str, float]:
    """The recall report of sampled latents ``(N, D)`` against the elites' own ``(N, D)`` (row i requested
    elite i)."""
    if sampled.shape != own.shape or own.dim() != 2 or len(own) < 2:
        raise ValueError(f"need (N, D) sampled and own latents with N >= 2, got {tuple(sampled.shape)} and "
                         f"{tuple(own.shape)}")
    sampled, own = sampled.double(), own.double()
    error = (sampled - own).norm(dim=1)
    pair = torch.cdist(own, own)
    pair.fill_diagonal_(float("inf"))
    gap = pair.min(dim=1).values.clamp_min(1e-12)
    nearest = torch.cdist(sampled, own).argmin(dim=1)
    return {
        "num_elites": len(own),
        "recall": float((nearest == torch.arange(len(own))).double().mean()),
        "median_relative_error": float((error / gap).median()),
        "mean_latent_error": float(error.mean()),
        "median_neighbour_gap": float(gap.median()),
        "latent_std": float(own.std()),
    }


def latent_recall(
    model: Any,
    archive: Any,
    guidance_scale: float | None = None,
    num_steps: int | None = None,
    seed: int = 0,
    sampler: str | None = None,
) -> dict[str, float]:
    """Sample one latent per elite of ``archive`` from a measure-conditioned
    :class:`~lightning_pdiff.models.ldm.LatentDiffusionModule` and report :func:`recall_statistics`.

    Raises:
        ValueError: A text-conditioned model (a label is shared by many elites, so no sample has one own elite),
            or measures that do not fit the model.
    """
    if model.hparams.conditioning != "measures":
        raise ValueError("latent recall needs a measure-conditioned model: a text label is shared by many elites")
    if archive.measure_dim != model.hparams.measure_dim:
        raise ValueError(f"the archive has {archive.measure_dim} measures, the model {model.hparams.measure_dim}")
    own = archive_latents(model, archive)
    measures = torch.from_numpy(np.array(archive.measures, dtype=np.float32))
    sampled = model.sample_latents(measures=measures, guidance_scale=guidance_scale, num_steps=num_steps, seed=seed,
                                   sampler=sampler)
    return recall_statistics(sampled.flatten(1).to(own.device), own)
