"""Composition trials and their metrics: :class:`CompositionResult` (success, reach and measure error per
segment), :func:`run_trial` and :func:`run_composition`."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from lightning_pdiff.evaluation.compose_pools import Conditioning, ConditionPool, Protocol
from lightning_pdiff.evaluation.compose_rollout import ComposedEpisodes, CompositionEvaluator
from lightning_pdiff.evaluation.metrics import mean_error_in_measure
from lightning_pdiff.models.protocols import PolicyGenerator


@dataclasses.dataclass
class CompositionResult(ComposedEpisodes):
    """Every trial of a composition run: the episodes stacked ``(T, B, S)`` and what each segment asked for.

    Attributes:
        segment_measures: ``(T, B, S, k)`` achieved per-segment measures (NaN where not reached alive).
        segment_lengths: ``(T, B, S)`` alive steps per segment.
        segment_returns: ``(T, B, S)`` return per segment.
        nonfinite: ``(T, B)`` episodes that went non-finite (failures).
        segment_length: Steps per segment.
        conditioning: ``"measures"`` or ``"text"``.
        requested: ``(T, B, S, k)`` requested measures, or ``(T, B, S)`` requested labels (object array).
        success_fraction: Share of the episode a robot must survive for a success.
    """

    conditioning: Conditioning
    requested: np.ndarray
    success_fraction: float
    protocol: Protocol = "archive"

    @property
    def num_trials(self) -> int:
        return self.segment_lengths.shape[0]

    @property
    def success_steps(self) -> int:
        """Fewest alive steps that count as a success: ``ceil(success_fraction * episode_length)``."""
        # Rounded first so that e.g. 0.07 * 100 = 7.000000000000001 does not ask for 8 steps.
        return math.ceil(round(self.success_fraction * self.episode_length, 9))

    @property
    def mean_return(self) -> float:
        """Mean return over the finite episodes (NaN if there is none)."""
        finite = self.returns[np.isfinite(self.returns)]
        return float(finite.mean()) if len(finite) else float("nan")

    @property
    def success(self) -> np.ndarray:
        """``(T, B)`` episodes that lasted at least :attr:`success_steps` and stayed finite."""
        return (self.episode_lengths >= self.success_steps) & ~self.nonfinite

    @property
    def mean_length_per_trial(self) -> np.ndarray:
        """``(T,)`` mean episode length over each trial's envs (non-finite episodes count as they ended)."""
        return self.episode_lengths.mean(axis=1)

    @property
    def trial_success(self) -> np.ndarray:
        """``(T,)`` paper protocol: the trial's mean episode length exceeds ``success_fraction`` of the episode."""
        return self.mean_length_per_trial > self.success_fraction * self.episode_length

    @property
    def success_rate_per_trial(self) -> np.ndarray:
        """``(T,)`` archive protocol: the share of successful episodes in each trial; paper protocol: 1 or 0,
        whether the trial succeeded."""
        if self.protocol == "paper":
            return self.trial_success.astype(np.float64)
        return self.success.mean(axis=1)

    def mem_per_segment(self) -> list[float] | None:
        """MEM of each segment index over trials and envs (segments reached alive only); ``None`` for text."""
        if self.conditioning != "measures":
            return None
        k = self.segment_measures.shape[-1]
        return [
            mean_error_in_measure(self.requested[:, :, s].reshape(-1, k), self.segment_measures[:, :, s].reshape(-1, k))
            for s in range(self.segments)
        ]

    def mem(self) -> float | None:
        """MEM over every segment reached alive (mean L2 between requested and achieved); ``None`` for text."""
        if self.conditioning != "measures":
            return None
        k = self.segment_measures.shape[-1]
        return mean_error_in_measure(self.requested.reshape(-1, k), self.segment_measures.reshape(-1, k))


def trial_rngs(seed: int, num_trials: int) -> list[np.random.Generator]:
    """One independent generator per trial, so trial ``t`` does not depend on how many trials run."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(num_trials)]


def run_trial(model: PolicyGenerator, evaluator: CompositionEvaluator, pool: ConditionPool,
              rng: np.random.Generator, guidance_scale: float | None = None,
              num_steps: int | None = None, sampler: str | None = None) -> tuple[np.ndarray, ComposedEpisodes]:
    """Draw ``(B, S)`` conditions, generate one policy for each and roll out the composed episodes.

    Args:
        model: The generator (a latent diffusion model).
        evaluator: The compiled composed rollout.
        pool: Where conditions come from (must match the model's conditioning).
        rng: This trial's generator: conditions, sampling seed and env seeds all come from it.
        guidance_scale: Classifier-free guidance scale (None: the model's default).
        num_steps: Sampling steps (None: the model's default).
        sampler: Diffusion sampler (None: the model's default).

    Returns:
        The requested conditions (``(B, S, k)`` measures or ``(B, S)`` labels) and the episodes.
    """
    b, s = evaluator.num_envs, evaluator.segments
    requested = pool.draw(rng, (b, s))
    sampling_seed = int(rng.integers(0, 2**31 - 1))
    env_seeds = rng.integers(0, 2**32, size=b, dtype=np.uint64)
    settings = dict(guidance_scale=guidance_scale, num_steps=num_steps, sampler=sampler, seed=sampling_seed)
    if pool.conditioning == "measures":
        generated = model.generate(measures=requested.reshape(b * s, -1), **settings)
    else:
        generated = model.generate(texts=[str(t) for t in requested.ravel()], **settings)
    params, obs_mean, obs_var = (a.reshape(b, s, -1) for a in generated.numpy())
    return requested, evaluator.evaluate(params, obs_mean, obs_var, env_seeds)


def run_composition(model: PolicyGenerator, evaluator: CompositionEvaluator, pool: ConditionPool,
                    num_trials: int = 10, success_fraction: float = 0.8, seed: int = 0,
                    guidance_scale: float | None = None, num_steps: int | None = None,
                    progress: bool | None = None, sampler: str | None = None) -> CompositionResult:
    """The composition protocol: ``num_trials`` trials of ``evaluator.num_envs`` composed episodes.

    Args:
        model: The generator.
        evaluator: The compiled composed rollout (compiled once, reused by every trial).
        pool: Conditions to draw from.
        num_trials: Trials ``T``.
        success_fraction: Share of the episode a robot must survive, in ``(0, 1]``.
        seed: Seed of the conditions, of the sampling noise and of the env resets.
        guidance_scale: Classifier-free guidance scale (None: the model's default).
        num_steps: Sampling steps (None: the model's default).
        progress: Show a tqdm bar over trials (None: only on a terminal).
        sampler: Diffusion sampler (None: the model's default).

    Raises:
        ValueError: ``num_trials`` not positive or ``success_fraction`` outside ``(0, 1]``.
    """
    from tqdm.auto import tqdm

    if num_trials <= 0:
        raise ValueError(f"num_trials must be positive, got {num_trials}")
    if not 0.0 < success_fraction <= 1.0:
        raise ValueError(f"success_fraction must lie in (0, 1], got {success_fraction}")
    requested, episodes = [], []
    # Closed however the loop ends (Ctrl-C included), so that what is printed next starts on its own line.
    with tqdm(trial_rngs(seed, num_trials), desc="compose", unit="trial",
              disable=None if progress is None else not progress) as bar:
        for rng in bar:
            req, eps = run_trial(model, evaluator, pool, rng, guidance_scale, num_steps, sampler)
            requested.append(req)
            episodes.append(eps)
            bar.set_postfix(alive=f"{eps.episode_lengths.mean():.0f}/{evaluator.episode_length}")
    return CompositionResult(
        segment_measures=np.stack([e.segment_measures for e in episodes]),
        segment_lengths=np.stack([e.segment_lengths for e in episodes]),
        segment_returns=np.stack([e.segment_returns for e in episodes]),
        nonfinite=np.stack([e.nonfinite for e in episodes]),
        segment_length=evaluator.segment_length,
        conditioning=pool.conditioning,
        requested=np.stack(requested),
        success_fraction=float(success_fraction),
        protocol=pool.protocol,
    )
