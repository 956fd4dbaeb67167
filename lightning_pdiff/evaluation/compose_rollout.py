"""Composed episodes rolled out: :class:`CompositionEvaluator` runs the ``composed`` variant of the rollout core
(:mod:`lightning_pdiff.evaluation.rollout`) and summarises it per segment."""

from __future__ import annotations

import dataclasses
import logging

import jax.numpy as jnp
import numpy as np

from lightning_pdiff.archive.spec import PolicySpec
from lightning_pdiff.evaluation.evaluator import ArrayLike, env_for_policies, policy_seeds, to_jax
from lightning_pdiff.evaluation.rollout import RolloutKey, compiled_rollout

log = logging.getLogger(__name__)


@dataclasses.dataclass
class ComposedEpisodes:
    """Results of composed episodes, env-major: ``(B, S)`` for ``B`` envs of ``S`` segments (numpy arrays).

    Arrays may carry leading axes (a :class:`CompositionResult` stacks trials first); the reductions below work
    over the segment axis, the last one.

    Attributes:
        segment_measures: ``(B, S, k)`` per-foot contact fractions over the alive steps of each segment (NaN for
            a segment the robot never reached alive, or for an episode that went non-finite).
        segment_lengths: ``(B, S)`` alive steps in each segment (``segment_length`` until the first ``done``).
        segment_returns: ``(B, S)`` return collected in each segment (NaN for a non-finite episode).
        nonfinite: ``(B,)`` True where an action, reward or observation was NaN/Inf while alive.
        segment_length: Steps per segment.
    """

    segment_measures: np.ndarray
    segment_lengths: np.ndarray
    segment_returns: np.ndarray
    nonfinite: np.ndarray
    segment_length: int

    @property
    def segments(self) -> int:
        return self.segment_lengths.shape[-1]

    @property
    def episode_length(self) -> int:
        """Steps of a whole composed episode."""
        return self.segments * self.segment_length

    @property
    def episode_lengths(self) -> np.ndarray:
        """``(B,)`` steps until the first ``done`` (at most :attr:`episode_length`)."""
        return self.segment_lengths.sum(axis=-1)

    @property
    def returns(self) -> np.ndarray:
        """``(B,)`` episode returns (NaN for non-finite episodes)."""
        return self.segment_returns.sum(axis=-1)

    @property
    def reached_per_segment(self) -> np.ndarray:
        """``(S,)`` share of episodes still alive when each segment starts (1 for the first)."""
        # A segment's first step is taken alive exactly when the robot survived everything before it.
        reached = self.segment_lengths > 0
        return reached.reshape(-1, self.segments).mean(axis=0)


class CompositionEvaluator:
    """Runs composed episodes: env ``i`` acts with policy ``(i, s)`` during segment ``s``, never reset.

    Args:
        env: Env name (a key of :data:`lightning_pdiff.envs.ENV_SPECS`).
        spec: Layout of the policies.
        num_envs: Episodes run in parallel ``B`` (the compiled batch).
        segments: Segments per episode ``S``.
        segment_length: Steps per segment.
        backend: Brax pipeline (``spring`` or ``generalized``).

    Raises:
        ValueError: non-positive sizes, a backend the feet measure cannot use, or policies whose observation or
            action sizes do not fit the env.
    """

    def __init__(self, env: str, spec: PolicySpec, num_envs: int, segments: int, segment_length: int,
                 backend: str = "spring") -> None:
        if min(num_envs, segments, segment_length) <= 0:
            raise ValueError(
                f"num_envs, segments and segment_length must be positive, got {num_envs}, {segments}, "
                f"{segment_length}"
            )
        self.env = env_for_policies(env, backend, spec)
        self.spec = spec
        self.num_envs, self.segments, self.segment_length = int(num_envs), int(segments), int(segment_length)
        self._key = RolloutKey("composed", env, backend, self.num_envs, spec, episode_length=self.segment_length,
                               segments=self.segments)

    @property
    def episode_length(self) -> int:
        """Steps of a whole composed episode."""
        return self.segments * self.segment_length

    def compile(self) -> None:
        """Compile now (otherwise the first :meth:`evaluate` does); once per shape."""
        compiled_rollout(self._key)

    def evaluate(self, params: ArrayLike, obs_mean: ArrayLike, obs_var: ArrayLike,
                 seed: int | np.ndarray = 0) -> ComposedEpisodes:
        """Roll out ``B`` composed episodes.

        Args:
            params: ``(B, S, P)`` flat parameters; ``params[i, s]`` drives env ``i`` during segment ``s``.
            obs_mean: ``(B, S, obs_dim)`` observation-normaliser means of those policies.
            obs_var: ``(B, S, obs_dim)`` their variances.
            seed: One seed for every env or ``(B,)`` per-env seeds; env ``i`` starts from the reset of the
                :class:`~lightning_pdiff.evaluation.evaluator.Evaluator`'s episode for its seed with
                ``num_episodes=1``.

        Returns:
            The :class:`ComposedEpisodes`.
        """
        b, s, o = self.num_envs, self.segments, self.spec.obs_dim
        args = (
            to_jax(params, "params", (b, s, self.spec.num_params)),
            to_jax(obs_mean, "obs_mean", (b, s, o)),
            to_jax(obs_var, "obs_var", (b, s, o)),
            jnp.asarray(policy_seeds(seed, b)),
        )
        out = {name: np.asarray(v) for name, v in compiled_rollout(self._key)(*args).items()}
        return _summarise(out, self.segment_length)


def _summarise(out: dict[str, np.ndarray], segment_length: int) -> ComposedEpisodes:
    lengths = out["length"].astype(np.int64)
    nonfinite = (out["nonfinite_steps"] > 0).any(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        measures = out["contacts"].astype(np.float64) / lengths[..., None]
    measures[lengths == 0] = np.nan
    measures[nonfinite] = np.nan
    returns = out["ret"].astype(np.float64)
    returns[nonfinite] = np.nan
    if nonfinite.any():
        log.warning("%d of %d composed episodes went non-finite (NaN/Inf); they count as failures",
                    int(nonfinite.sum()), len(nonfinite))
    return ComposedEpisodes(measures, lengths, returns, nonfinite, segment_length)
