"""Non-generative baselines for archive reconstruction.

:class:`PCABaseline` is what a user might pick instead of a generative model: a linear code of the archive. Each
elite becomes ``k`` numbers (as many as the VAE's latent has) and is reconstructed from them. It cannot generate
for a new condition, but it reconstructs well, so the trained models have to beat it on reconstruction.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from lightning_pdiff.archive import Archive
from lightning_pdiff.models.protocols import Policies

#: Floor on normaliser variances before their logarithm.
VAR_FLOOR = 1e-8


class PCABaseline:
    """PCA of every elite's parameters and observation normaliser, fitted on the whole archive.

    Features per elite are ``[params (P), obs_mean (o), log obs_var (o)]``. The two normaliser blocks are rescaled
    so that their average per-column variance equals the parameters' (neither block dominates by its units);
    the scaling is undone on reconstruction. The fit uses the ``N x N`` Gram matrix, accumulated over column
    chunks in float64, so a large archive never needs an ``N x D`` float64 copy.

    Args:
        archive: The archive to fit.
        components: Principal components kept (``k``); at most ``N - 1``.
        include_normalizer: Also encode the obs normaliser (else every reconstruction keeps its elite's own
            normaliser, which then is not compressed).
        chunk_columns: Columns per chunk of the Gram accumulation.

    Raises:
        ValueError: ``components`` is not in ``[1, N - 1]``.
    """

    def __init__(
        self, archive: Archive, components: int, include_normalizer: bool = True, chunk_columns: int = 8192
    ) -> None:
        n = len(archive)
        if not 1 <= components <= n - 1:
            raise ValueError(f"components must be in [1, {n - 1}] for an archive of {n} elites, got {components}")
        self.components = int(components)
        self.include_normalizer = include_normalizer
        self.num_params = archive.spec.num_params
        self.obs_dim = archive.spec.obs_dim
        x = self._features(archive.params, archive.obs_mean, archive.obs_var, scaled=False)
        self.mean = x.mean(0)
        self.scale = self._block_scales(x)
        xc = (x - self.mean) / self.scale
        gram = np.zeros((n, n), np.float64)
        for s in range(0, xc.shape[1], chunk_columns):
            block = xc[:, s : s + chunk_columns].astype(np.float64)
            gram += block @ block.T
        eigval, eigvec = np.linalg.eigh(gram)
        order = np.argsort(eigval)[::-1]
        eigval, eigvec = np.clip(eigval[order], 0.0, None), eigvec[:, order]
        sv = np.sqrt(eigval[: self.components])
        # Right singular vectors: V_k = Xc^T U_k / s_k (k x D).
        self.basis = ((eigvec[:, : self.components] / np.where(sv > 0, sv, 1.0)).T @ xc).astype(np.float32)
        self.explained_variance_ratio = float(eigval[: self.components].sum() / max(eigval.sum(), 1e-300))

    @property
    def feature_dim(self) -> int:
        return self.num_params + (2 * self.obs_dim if self.include_normalizer else 0)

    def stored_numbers(self, num_elites: int) -> int:
        """Numbers needed to reconstruct ``num_elites`` elites: the basis, the mean and every elite's code."""
        return (self.components + 1) * self.feature_dim + num_elites * self.components

    def _features(self, params: Any, obs_mean: Any, obs_var: Any, scaled: bool = True) -> np.ndarray:
        cols = [np.asarray(params, np.float32)]
        if self.include_normalizer:
            cols += [np.asarray(obs_mean, np.float32),
                     np.log(np.maximum(np.asarray(obs_var, np.float32), VAR_FLOOR))]
        x = np.concatenate(cols, axis=1)
        return (x - self.mean) / self.scale if scaled else x

    def _block_scales(self, x: np.ndarray) -> np.ndarray:
        scale = np.ones(x.shape[1], np.float32)
        if not self.include_normalizer:
            return scale
        var = x.astype(np.float64).var(0)
        p, o = self.num_params, self.obs_dim
        target = var[:p].mean()
        for s in (slice(p, p + o), slice(p + o, p + 2 * o)):
            block = var[s].mean()
            scale[s] = np.sqrt(block / target) if block > 0 and target > 0 else 1.0
        return scale

    def encode(self, params: Any, obs_mean: Any, obs_var: Any) -> np.ndarray:
        """``(B, k)`` codes of policies."""
        return self._features(params, obs_mean, obs_var) @ self.basis.T

    def decode(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """``(B, k)`` codes -> ``(params, obs_mean, obs_var)`` (normaliser ``None`` without ``include_normalizer``)."""
        x = (codes @ self.basis) * self.scale + self.mean
        p, o = self.num_params, self.obs_dim
        if not self.include_normalizer:
            return x[:, :p], None, None
        return x[:, :p], x[:, p : p + o], np.exp(x[:, p + o : p + 2 * o])

    @torch.no_grad()
    def make_policies(self, elites: Mapping[str, Any], seed: int = 0) -> Policies:
        """:class:`~lightning_pdiff.models.protocols.PolicySource`: each elite reconstructed from its projection
        (``seed`` unused: deterministic)."""
        params, mean, var = (elites[k].cpu().numpy() for k in ("params", "obs_mean", "obs_var"))
        rec_p, rec_m, rec_v = self.decode(self.encode(params, mean, var))
        if rec_m is None:
            rec_m, rec_v = mean, var
        return tuple(torch.from_numpy(np.ascontiguousarray(a, np.float32)) for a in (rec_p, rec_m, rec_v))
