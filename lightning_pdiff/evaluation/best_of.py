"""Best-of-K sampling: generate K policies for one measure request, roll them out, keep the closest.

This is the top-k protocol of Make-An-Agent (Liang et al., 2024): a conditional generator of policy parameters is
asked ``K`` times for the same behaviour, every sample is rolled out, and the one whose measured behaviour is best
(here: whose measured measures lie closest to the request) is kept. The K policies are rolled out as one batch
through the :class:`~lightning_pdiff.evaluation.evaluator.Evaluator`, so the rollout compiles once for the batch
shape.

Distances are Euclidean in measure space with each measure scaled to its grid bounds (``(m - lower) / (upper -
lower)``), so a distance of 0.1 is a tenth of the measure range: 5 cells of a 50-cell axis. A request farther than
:data:`FAR_FROM_ELITES` from every elite the model was trained on asks for a behaviour the model never saw; the
command warns then (the result may still land there, but nothing in the training data says it can).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

#: A request farther than this from the nearest training elite (measures scaled to the grid bounds, Euclidean) is
#: far from everything the model saw: a tenth of the range, 5 cells of a 50-cell axis, 1 cell of a 10-cell one.
FAR_FROM_ELITES = 0.1


def scaled_distance(a: np.ndarray, b: np.ndarray, lower: Sequence[float], upper: Sequence[float]) -> np.ndarray:
    """Euclidean distances between measures ``a (..., k)`` and ``b (..., k)`` (broadcast), each measure divided by
    its grid range ``upper - lower``."""
    span = np.asarray(upper, np.float64) - np.asarray(lower, np.float64)
    diff = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) / span
    return np.sqrt(np.sum(diff**2, axis=-1))


def nearest_elite_distance(request: Sequence[float], elite_measures: np.ndarray, lower: Sequence[float],
                           upper: Sequence[float]) -> float:
    """Scaled distance (:func:`scaled_distance`) from ``request (k,)`` to the nearest of ``elite_measures (N, k)``
    (``inf`` for an empty archive)."""
    elites = np.asarray(elite_measures, np.float64)
    if not len(elites):
        return float("inf")
    return float(scaled_distance(elites, np.asarray(request, np.float64)[None], lower, upper).min())


@dataclasses.dataclass
class BestOf:
    """The K rolled-out samples of one request and the one kept.

    Attributes:
        chosen: Index (in ``0..K-1``) of the kept policy: the smallest :attr:`distances`.
        params: ``(K, P)`` flat parameters of every sample.
        obs_mean: ``(K, obs_dim)`` their observation-normaliser means.
        obs_var: ``(K, obs_dim)`` their variances.
        measures: ``(K, k)`` measured measures (mean over the episodes; NaN for a policy that produced NaN/Inf).
        objectives: ``(K,)`` mean episode returns (NaN likewise).
        alive: ``(K,)`` whether every episode lasted the whole episode length.
        distances: ``(K,)`` scaled distance of each measured measure to the request (``inf`` for NaN results).
    """

    chosen: int
    params: np.ndarray
    obs_mean: np.ndarray
    obs_var: np.ndarray
    measures: np.ndarray
    objectives: np.ndarray
    alive: np.ndarray
    distances: np.ndarray

    @property
    def k(self) -> int:
        return len(self.distances)

    def record(self) -> dict[str, Any]:
        """What a policy file records about the choice (JSON-serialisable)."""
        i = self.chosen
        return {
            "k": self.k,
            "chosen": i,
            "protocol": "top-k of Make-An-Agent: closest measured measures to the request",
            "measured_measures": [float(m) for m in self.measures[i]],
            "distance": float(self.distances[i]),
            "objective": float(self.objectives[i]),
            "alive": bool(self.alive[i]),
            "distances": [float(d) for d in self.distances],
        }


def best_of(model: Any, request: Sequence[float], k: int, evaluator: Any, lower: Sequence[float],
            upper: Sequence[float], seed: int = 0, **sampling: Any) -> BestOf:
    """Generate ``k`` policies for the measures ``request`` and keep the one whose measured measures are closest.

    Args:
        model: A measure-conditioned :class:`~lightning_pdiff.models.ldm.LatentDiffusionModule` (anything with its
            ``generate(measures=..., seed=..., **sampling)``).
        request: ``(k_measures,)`` target measures.
        k: Samples to draw (one sampling pass with a batch of ``k`` copies of the request).
        evaluator: An :class:`~lightning_pdiff.evaluation.evaluator.Evaluator` for the model's policies.
        lower: The measure grid's lower bounds (distances are scaled to the bounds).
        upper: Its upper bounds.
        seed: Seed of the sampling noise and of the episodes' reset keys (every sample gets the same episodes).
        **sampling: ``guidance_scale``, ``num_steps``, ``sampler`` as :meth:`generate` takes them.

    Raises:
        ValueError: ``k`` below 1.
    """
    import torch

    if k < 1:
        raise ValueError(f"--best-of must be at least 1, got {k}")
    conditions = torch.tensor([list(request)] * k, dtype=torch.float32)
    with torch.no_grad():
        generated = model.generate(measures=conditions, seed=seed, **sampling)
    params = generated.params.detach().cpu().numpy().astype(np.float32)
    mean = generated.obs_mean.detach().cpu().numpy().astype(np.float32)
    var = generated.obs_var.detach().cpu().numpy().astype(np.float32)
    res = evaluator.evaluate(params, mean, var, seed=seed)
    measured = np.asarray(res.measures, np.float64)
    distances = scaled_distance(measured, np.asarray(request, np.float64)[None], lower, upper)
    distances = np.where(np.isfinite(distances), distances, np.inf)
    alive = (res.episode_lengths.min(axis=1) >= evaluator.episode_length) & ~res.nonfinite
    return BestOf(chosen=int(np.argmin(distances)), params=params, obs_mean=mean, obs_var=var, measures=measured,
                  objectives=np.asarray(res.objectives, np.float64), alive=alive, distances=distances)
