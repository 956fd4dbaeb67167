"""The paper's evaluation metrics, as plain functions and as accumulating torchmetrics ``Metric`` classes.

Functions take numpy arrays, torch tensors or sequences and return Python floats computed in float64. The
``Metric`` classes accumulate over batches and DDP ranks and compute exactly what the functions compute on the
concatenated inputs.

Non-finite values (a policy whose rollout blew up returns NaN):

* :func:`reward_ratio` counts a non-finite generated objective as ``nan_value`` (default ``0.0``: the policy
  earned nothing); pass the env's minimum return to be stricter. Dropping such policies instead would reward a
  generator for producing broken policies.
* Measure-based metrics (:func:`measure_js_divergence`, :func:`mean_error_in_measure`, :func:`coverage`) drop
  rows with a non-finite measure (a distance to NaN has no meaning); the reward ratio already charges for them.
  With no finite rows left they return NaN.
* Original objectives, and the elites' objectives given to :func:`qd_score`, must be finite (``ValueError``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from lightning_pdiff.archive.archive import GridSpec

# The one QD score lives with the archive (``archive`` may not import ``evaluation``); re-exported here.
from lightning_pdiff.archive.archive import qd_score as qd_score  # noqa: E402

ArrayLike = np.ndarray | torch.Tensor | Sequence[float] | Sequence[Sequence[float]]

#: How :func:`gaussian_js_divergence` builds the mixture Gaussian ``M`` (see there).
MixtureCovariance = Literal["moment_matched", "average"]

#: Upper bound of the Jensen-Shannon divergence in nats.
JS_MAX = math.log(2.0)


def _to_numpy(x: ArrayLike) -> np.ndarray:
    """Float64 numpy copy of ``x`` (a torch tensor is detached and moved to the CPU first)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _as_measures(x: ArrayLike, name: str) -> np.ndarray:
    """``x`` as a ``(N, k)`` float64 array; a 1-D input is read as ``N`` one-dimensional measures."""
    m = _to_numpy(x)
    if m.ndim == 1:
        m = m[:, None]
    if m.ndim != 2:
        raise ValueError(f"{name} must have shape (N, k), got {m.shape}")
    return m


def _finite_rows(m: np.ndarray) -> np.ndarray:
    return np.isfinite(m).all(axis=1)


# ------------------------------------------------------------------------------------------- reward ratio
def reward_ratio(generated_objectives: ArrayLike, original_objectives: ArrayLike, nan_value: float = 0.0) -> float:
    """``sum(generated) / sum(original)``: the share of the originals' return the generated policies recover.

    Args:
        generated_objectives: ``(N,)`` returns of the generated policies; non-finite entries count as
            ``nan_value``.
        original_objectives: ``(N,)`` returns of the originals they were conditioned on (same evaluation).
        nan_value: Return credited to a generated policy whose rollout gave NaN or Inf.

    Raises:
        ValueError: shapes differ, an original objective is not finite, or the originals' sum is not positive
            (the ratio then has no meaning).
    """
    gen, orig = _to_numpy(generated_objectives).ravel(), _to_numpy(original_objectives).ravel()
    if gen.shape != orig.shape:
        raise ValueError(f"generated objectives {gen.shape} and original objectives {orig.shape} differ in shape")
    if not np.isfinite(orig).all():
        raise ValueError("original objectives must be finite")
    return _ratio_of_sums(float(np.where(np.isfinite(gen), gen, nan_value).sum()), float(orig.sum()))


def _ratio_of_sums(generated_sum: float, original_sum: float) -> float:
    if not original_sum > 0.0:
        raise ValueError(f"reward ratio needs a positive sum of original objectives, got {original_sum}")
    return generated_sum / original_sum


# --------------------------------------------------------------------------------------- JS divergence
def gaussian_kl_divergence(mean_p: ArrayLike, cov_p: ArrayLike, mean_q: ArrayLike, cov_q: ArrayLike) -> float:
    """``KL(N(mean_p, cov_p) || N(mean_q, cov_q))`` in nats (closed form).

    Args:
        mean_p: ``(k,)``.
        cov_p: ``(k, k)`` positive definite.
        mean_q: ``(k,)``.
        cov_q: ``(k, k)`` positive definite.

    Raises:
        ValueError: a covariance is not positive definite.
    """
    mp, mq = _to_numpy(mean_p).ravel(), _to_numpy(mean_q).ravel()
    sp, sq = np.atleast_2d(_to_numpy(cov_p)), np.atleast_2d(_to_numpy(cov_q))
    sign_p, logdet_p = np.linalg.slogdet(sp)
    sign_q, logdet_q = np.linalg.slogdet(sq)
    if sign_p <= 0 or sign_q <= 0:
        raise ValueError("Gaussian KL divergence needs positive definite covariances")
    diff = mq - mp
    trace = np.trace(np.linalg.solve(sq, sp))
    mahalanobis = diff @ np.linalg.solve(sq, diff)
    return float(0.5 * (trace + mahalanobis - len(mp) + logdet_q - logdet_p))


def gaussian_js_divergence(
    mean_p: ArrayLike,
    cov_p: ArrayLike,
    mean_q: ArrayLike,
    cov_q: ArrayLike,
    mixture: MixtureCovariance = "moment_matched",
) -> float:
    """Closed-form approximation of the Jensen-Shannon divergence (nats) between two Gaussians P and Q.

    The true JS, ``0.5 KL(P || (P+Q)/2) + 0.5 KL(Q || (P+Q)/2)``, has no closed form because the mixture is
    not Gaussian. This replaces the mixture by one Gaussian ``M = N((mu_p + mu_q) / 2, S_M)`` and returns
    ``0.5 KL(P || M) + 0.5 KL(Q || M)``, clipped to ``[0, ln 2]``. ``mixture`` picks ``S_M``:

    * ``"moment_matched"`` (default): ``S_M = (S_p + S_q) / 2 + (mu_p - mu_q)(mu_p - mu_q)^T / 4``, the
      mixture's exact covariance. For any distribution ``R``, ``0.5 KL(P||R) + 0.5 KL(Q||R) = JS(P, Q) +
      KL(mix || R)``, and this ``M`` minimises ``KL(mix || R)`` over Gaussians, so it is the tightest
      approximation of this form, and an upper bound on the true JS. It reduces to
      ``0.5 ln det S_M - 0.25 ln det S_p - 0.25 ln det S_q``.
    * ``"average"``: ``S_M = (S_p + S_q) / 2``, as in the research code behind the paper's numbers. Also an
      upper bound, never below ``"moment_matched"``, and much looser when the means are far apart.

    Both grow without bound as the means separate (the true JS tends to ``ln 2``), so values above ``ln 2``
    are clipped to ``ln 2``; rounding below 0 is clipped to 0.

    Args:
        mean_p: ``(k,)``.
        cov_p: ``(k, k)`` positive definite.
        mean_q: ``(k,)``.
        cov_q: ``(k, k)`` positive definite.
        mixture: Covariance of the Gaussian standing in for the mixture.
    """
    mp, mq = _to_numpy(mean_p).ravel(), _to_numpy(mean_q).ravel()
    sp, sq = np.atleast_2d(_to_numpy(cov_p)), np.atleast_2d(_to_numpy(cov_q))
    cov_m = 0.5 * (sp + sq)
    if mixture == "moment_matched":
        diff = mp - mq
        cov_m = cov_m + 0.25 * np.outer(diff, diff)
    elif mixture != "average":
        raise ValueError(f"unknown mixture covariance {mixture!r} (expected 'moment_matched' or 'average')")
    mean_m = 0.5 * (mp + mq)
    js = 0.5 * (gaussian_kl_divergence(mp, sp, mean_m, cov_m) + gaussian_kl_divergence(mq, sq, mean_m, cov_m))
    return float(np.clip(js, 0.0, JS_MAX))


def fit_gaussian(measures: ArrayLike, cov_eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-likelihood Gaussian fit of a measure set, regularised to be positive definite.

    Args:
        measures: ``(N, k)``, all rows finite, ``N >= 1``.
        cov_eps: Added to the covariance's diagonal. Measures live in [0, 1], so ``1e-6`` (a standard deviation
            of 1e-3, far below a grid cell) only matters for degenerate sets: all measures equal, fewer rows
            than dimensions, or measures on a line.

    Returns:
        ``(mean (k,), cov (k, k))``; ``cov = mean((x - mean)(x - mean)^T) + cov_eps * I`` (divisor ``N``, so
        one row is enough).
    """
    m = _as_measures(measures, "measures")
    mean = m.mean(axis=0)
    centred = m - mean
    cov = centred.T @ centred / len(m) + cov_eps * np.eye(m.shape[1])
    return mean, cov


def measure_js_divergence(
    generated_measures: ArrayLike,
    original_measures: ArrayLike,
    mixture: MixtureCovariance = "moment_matched",
    cov_eps: float = 1e-6,
) -> float:
    """Jensen-Shannon divergence (nats, in ``[0, ln 2]``) between Gaussian fits of two measure sets.

    Each set is fitted by :func:`fit_gaussian` (rows with a non-finite value dropped) and the fits are compared
    by :func:`gaussian_js_divergence`. Identical sets give 0; a collapsed set (all measures equal) against a
    spread one gives ``ln 2`` once ``cov_eps`` dominates, as the true JS between a point mass and a density does.

    Args:
        generated_measures: ``(N, k)`` measures achieved by the generated policies.
        original_measures: ``(M, k)`` measures of the originals.
        mixture: See :func:`gaussian_js_divergence`.
        cov_eps: See :func:`fit_gaussian`.

    Returns:
        The divergence, or NaN when a set has no finite row.
    """
    gen = _as_measures(generated_measures, "generated measures")
    orig = _as_measures(original_measures, "original measures")
    if gen.shape[1] != orig.shape[1]:
        raise ValueError(f"generated measures have {gen.shape[1]} dims, original measures {orig.shape[1]}")
    gen, orig = gen[_finite_rows(gen)], orig[_finite_rows(orig)]
    if len(gen) == 0 or len(orig) == 0:
        return float("nan")
    mean_g, cov_g = fit_gaussian(gen, cov_eps)
    mean_o, cov_o = fit_gaussian(orig, cov_eps)
    return gaussian_js_divergence(mean_g, cov_g, mean_o, cov_o, mixture)


# ------------------------------------------------------------------------------------------------- MEM
def _l2_errors(target_measures: ArrayLike, achieved_measures: ArrayLike) -> np.ndarray:
    """Per-row L2 distances ``(N',)`` over the rows where both measures are finite."""
    target = _as_measures(target_measures, "target measures")
    achieved = _as_measures(achieved_measures, "achieved measures")
    if target.shape != achieved.shape:
        raise ValueError(f"target measures {target.shape} and achieved measures {achieved.shape} differ in shape")
    keep = _finite_rows(target) & _finite_rows(achieved)
    return np.linalg.norm(achieved[keep] - target[keep], axis=1)


def mean_error_in_measure(target_measures: ArrayLike, achieved_measures: ArrayLike) -> float:
    """MEM: mean L2 distance between the conditioning measures and the measures the policies achieved.

    Args:
        target_measures: ``(N, k)`` measures the generator was conditioned on.
        achieved_measures: ``(N, k)`` measures of the rollouts; rows with a non-finite value are dropped.

    Returns:
        The mean distance (measure units), or NaN with no finite row.
    """
    errors = _l2_errors(target_measures, achieved_measures)
    return float(errors.mean()) if len(errors) else float("nan")


# ---------------------------------------------------------------------------------- archive-level metrics
def coverage(measures: ArrayLike, grid: GridSpec) -> float:
    """Fraction of ``grid``'s cells holding at least one of ``measures`` ``(N, k)`` (non-finite rows dropped)."""
    m = _as_measures(measures, "measures")
    if m.shape[1] != grid.measure_dim:
        raise ValueError(f"measures have {m.shape[1]} dims, grid has {grid.measure_dim}")
    m = m[_finite_rows(m)]
    return float(len(np.unique(grid.cell_index(m))) / grid.num_cells)


@dataclasses.dataclass(frozen=True)
class ObjectiveCDF:
    """The paper's archive CDF: the percentage of grid cells whose elite's objective exceeds each threshold.

    Attributes:
        thresholds: ``(T,)`` increasing objective values ``x``.
        percent_cells: ``(T,)`` ``100 * #{cells with objective > x} / num_cells`` (all cells of the grid, so
            the curve starts at the coverage in percent).
    """

    thresholds: np.ndarray
    percent_cells: np.ndarray


def objective_cdf(
    objectives: ArrayLike, num_cells: int, thresholds: ArrayLike | None = None, num_thresholds: int = 101
) -> ObjectiveCDF:
    """:class:`ObjectiveCDF` of an archive's elites.

    Args:
        objectives: ``(E,)`` objectives of the elites (one per filled cell).
        num_cells: Cells in the whole grid.
        thresholds: ``(T,)`` thresholds; default ``num_thresholds`` evenly spaced from the lowest objective
            (just below it, so the first point is the coverage) to the highest. Pass the same thresholds to
            compare archives point by point.
        num_thresholds: Number of default thresholds.
    """
    obj = np.sort(_to_numpy(objectives).ravel())
    if thresholds is None:
        if len(obj) == 0:
            x = np.zeros(0)
        else:
            # Start a hair below the minimum so the strict ">" counts every elite at the first point.
            lo = np.nextafter(obj[0], -np.inf)
            x = np.linspace(lo, obj[-1], num_thresholds)
    else:
        x = _to_numpy(thresholds).ravel()
    above = len(obj) - np.searchsorted(obj, x, side="right")
    return ObjectiveCDF(thresholds=x, percent_cells=100.0 * above / num_cells)


# ----------------------------------------------------------------------------------- torchmetrics classes
class RewardRatio(Metric):
    """:func:`reward_ratio` accumulated over batches and ranks (sums of generated and original objectives)."""

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    generated_sum: torch.Tensor
    original_sum: torch.Tensor

    def __init__(self, nan_value: float = 0.0, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.nan_value = float(nan_value)
        self.add_state("generated_sum", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("original_sum", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, generated_objectives: torch.Tensor, original_objectives: torch.Tensor) -> None:
        """Add ``(B,)`` generated objectives and the ``(B,)`` original objectives they are compared with."""
        gen = torch.as_tensor(generated_objectives, dtype=torch.float64, device=self.device).flatten()
        orig = torch.as_tensor(original_objectives, dtype=torch.float64, device=self.device).flatten()
        if gen.shape != orig.shape:
            raise ValueError(f"generated objectives {tuple(gen.shape)} and originals {tuple(orig.shape)} differ")
        if not torch.isfinite(orig).all():
            raise ValueError("original objectives must be finite")
        gen = torch.where(torch.isfinite(gen), gen, torch.full_like(gen, self.nan_value))
        self.generated_sum += gen.sum()
        self.original_sum += orig.sum()

    def compute(self) -> torch.Tensor:
        return torch.tensor(_ratio_of_sums(float(self.generated_sum), float(self.original_sum)), dtype=torch.float64)


class MeasureJSDivergence(Metric):
    """:func:`measure_js_divergence` over all measures seen (both sets are kept and gathered across ranks)."""

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    generated: list[torch.Tensor]
    original: list[torch.Tensor]

    def __init__(self, mixture: MixtureCovariance = "moment_matched", cov_eps: float = 1e-6, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.mixture: MixtureCovariance = mixture
        self.cov_eps = float(cov_eps)
        self.add_state("generated", default=[], dist_reduce_fx="cat")
        self.add_state("original", default=[], dist_reduce_fx="cat")

    def update(self, generated_measures: torch.Tensor, original_measures: torch.Tensor) -> None:
        """Add ``(B, k)`` generated and ``(B', k)`` original measures (the sets need not be paired)."""
        for name, x in (("generated", generated_measures), ("original", original_measures)):
            t = torch.as_tensor(x, dtype=torch.float64, device=self.device)
            getattr(self, name).append(t[:, None] if t.dim() == 1 else t)

    def compute(self) -> torch.Tensor:
        value = measure_js_divergence(
            dim_zero_cat(self.generated), dim_zero_cat(self.original), self.mixture, self.cov_eps
        )
        return torch.tensor(value, dtype=torch.float64)


class MeanErrorInMeasure(Metric):
    """:func:`mean_error_in_measure` accumulated over batches and ranks (sum of L2 errors and their count)."""

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    error_sum: torch.Tensor
    count: torch.Tensor

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.add_state("error_sum", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", default=torch.tensor(0, dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, target_measures: torch.Tensor, achieved_measures: torch.Tensor) -> None:
        """Add ``(B, k)`` conditioning measures and the ``(B, k)`` measures achieved."""
        errors = _l2_errors(target_measures, achieved_measures)
        self.error_sum += float(errors.sum())
        self.count += len(errors)

    def compute(self) -> torch.Tensor:
        n = int(self.count)
        return torch.tensor(float(self.error_sum) / n if n else float("nan"), dtype=torch.float64)
