"""Sequential behaviour composition: one episode, a newly generated policy for a new condition every segment.

The paper's protocol: an episode of ``segments x segment_length`` steps (4 x 250); at the
start of each segment the env switches to a policy generated for a freshly drawn condition, without resetting
the Brax state, so each policy has to take over the gait its predecessor left behind. An episode succeeds when
the robot stays alive (no ``done``) for at least ``success_fraction`` of its steps (80%). A trial runs
``num_envs`` such episodes in parallel (50) and the success rate is averaged over trials (10).

Two protocols (``protocol``):

* ``"archive"`` (the default): conditions are drawn from the archive the model was trained on, so every requested
  behaviour is achievable, a new sequence per env, and success is counted per env (alive for at least
  ``success_fraction`` of the steps).

  - measure models: the measures of archive elites drawn uniformly at random (with replacement), one per
    ``(env, segment)``. Points of the measure box no elite reached are never asked for.
  - text models: the archive's *distinct* labels (optionally only those containing, or not containing, a
    substring), drawn uniformly, so a label shared by many elites is not asked for more often than a rare one.

* ``"paper"`` (the research code's notebook): per trial *one* sequence of conditions shared by every env:
  measures drawn uniformly from the measure box (``rand(segments, k)`` scaled to the grid's ranges), or labels
  drawn from the label set; a trial succeeds when the *mean* episode length over its envs exceeds
  ``success_fraction`` of the episode (800 of 1000 steps). The success rate is the share of successful trials.

:class:`ArchiveBaseline` answers each condition with an archive elite (the nearest in measure space, or one
with that label): the same protocol run on it separates the cost of switching policies mid-episode from the
model's own error.

:class:`CompositionEvaluator` is the compiled rollout: ``jit(vmap(envs)(scan(segments)(scan(steps))))``, compiled
once per ``(env, backend, num_envs, segments, segment_length, policy spec)`` and reused across trials. Per
segment it returns the feet-contact fractions over the steps the robot was still alive, the alive steps and the
return. Actions are deterministic (the mean action), as in the evaluator's default.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure

from lightning_pdiff.archive.spec import OBS_NORM_EPS, PolicySpec
from lightning_pdiff.evaluation.evaluator import (
    ArrayLike,
    env_for_policies,
    mlp_layers,
    mlp_mean_action,
    policy_seeds,
    reset_keys,
    setup_compilation_cache,
    shared_env,
    to_jax,
)
from lightning_pdiff.evaluation.metrics import mean_error_in_measure
from lightning_pdiff.models.protocols import PolicyGenerator

if TYPE_CHECKING:
    import torch
    from matplotlib.axes import Axes

    from lightning_pdiff.archive import Archive
    from lightning_pdiff.models.loading import LoadedModel
    from lightning_pdiff.models.protocols import GeneratedPolicies

log = logging.getLogger(__name__)

Conditioning = Literal["measures", "text"]
Protocol = Literal["archive", "paper"]


# ------------------------------------------------------------------------------------------ compiled rollout
@dataclasses.dataclass(frozen=True)
class _ComposeKey:
    env: str
    backend: str
    num_envs: int
    segments: int
    segment_length: int
    spec: PolicySpec


_COMPILED: dict[_ComposeKey, Callable[..., Any]] = {}


def _build_composed_rollout(key: _ComposeKey) -> Callable[..., Any]:
    """The un-jitted rollout ``(params (B,S,P), mean (B,S,o), var (B,S,o), seeds (B,) uint32) -> dict``.

    The outputs are per ``(env, segment)``, summed over the steps taken alive: ``ret``, ``contacts`` (``(B, S,
    k)`` steps with each foot down), ``length`` (alive steps) and ``nonfinite_steps`` (steps with a NaN/Inf
    action, reward or observation).
    """
    env = shared_env(key.env, key.backend, False)
    zero_sums = dict(ret=jnp.zeros(()), contacts=jnp.zeros((env.measure_dim,)), length=jnp.zeros((), jnp.int32),
                     nonfinite_steps=jnp.zeros((), jnp.int32))

    def segment(carry: tuple[Any, jax.Array], policy: tuple[jax.Array, jax.Array, jax.Array]):
        flat, mean, var = policy
        _, layers = mlp_layers(key.spec, flat)
        inv_std = 1.0 / jnp.sqrt(var + OBS_NORM_EPS)

        def step(c: tuple[Any, jax.Array, dict[str, jax.Array]], _: None):
            state, alive, sums = c
            action = mlp_mean_action(layers, key.spec.activation, (state.obs - mean) * inv_std)
            nxt, contact = env.step(state, action)
            finite = jnp.all(jnp.isfinite(action)) & jnp.isfinite(nxt.reward) & jnp.all(jnp.isfinite(state.obs))
            values = dict(ret=nxt.reward, contacts=contact.astype(jnp.float32), length=jnp.ones((), jnp.int32),
                          nonfinite_steps=(~finite).astype(jnp.int32))
            # `where`, not a multiplication by the mask: steps after done (possibly NaN) must add exactly 0.
            sums = jax.tree.map(lambda total, x: total + jnp.where(alive, x, jnp.zeros_like(x)), sums, values)
            return (nxt, alive & (nxt.done == 0), sums), None

        (state, alive, sums), _ = jax.lax.scan(step, (*carry, zero_sums), None, length=key.segment_length)
        # The Brax state and the alive flag carry into the next segment: no reset between policies.
        return (state, alive), sums

    def one_env(flat: jax.Array, mean: jax.Array, var: jax.Array, seed: jax.Array) -> dict[str, jax.Array]:
        # The reset of the evaluator's single episode for this seed, so the two can be compared directly.
        reset_key = reset_keys(seed, 1)[0][0]
        _, per_segment = jax.lax.scan(segment, (env.reset(reset_key), jnp.array(True)), (flat, mean, var))
        return per_segment

    return jax.vmap(one_env)


def _compiled_composed_rollout(key: _ComposeKey) -> Callable[..., Any]:
    """The AOT-compiled rollout for ``key`` (compiled on first request, then reused)."""
    fn = _COMPILED.get(key)
    if fn is None:
        setup_compilation_cache()
        b, s, o = key.num_envs, key.segments, key.spec.obs_dim
        shapes = (
            jax.ShapeDtypeStruct((b, s, key.spec.num_params), jnp.float32),
            jax.ShapeDtypeStruct((b, s, o), jnp.float32),
            jax.ShapeDtypeStruct((b, s, o), jnp.float32),
            jax.ShapeDtypeStruct((b,), jnp.uint32),
        )
        fn = jax.jit(_build_composed_rollout(key)).lower(*shapes).compile()
        _COMPILED[key] = fn
    return fn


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
        self._key = _ComposeKey(env, backend, self.num_envs, self.segments, self.segment_length, spec)

    @property
    def episode_length(self) -> int:
        """Steps of a whole composed episode."""
        return self.segments * self.segment_length

    def compile(self) -> None:
        """Compile now (otherwise the first :meth:`evaluate` does); once per shape."""
        _compiled_composed_rollout(self._key)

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
        out = {name: np.asarray(v) for name, v in _compiled_composed_rollout(self._key)(*args).items()}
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


# ---------------------------------------------------------------------------------------------- conditions
def label_pool(labels: Sequence[str] | None, include: str | None = None, exclude: str | None = None) -> list[str]:
    """The distinct labels composition draws from, sorted.

    Args:
        labels: One label per elite (an archive's ``labels``).
        include: Keep only labels containing this substring (case-insensitive), e.g. ``"quickly"``.
        exclude: Drop labels containing this substring (case-insensitive), e.g. ``"fall"``.

    Raises:
        ValueError: no labels at all, or none left after the filters.
    """
    if not labels:
        raise ValueError("the archive has no text labels; a text-conditioned model draws its conditions from them")
    pool = sorted(set(labels))
    if include is not None:
        pool = [t for t in pool if include.lower() in t.lower()]
    if exclude is not None:
        pool = [t for t in pool if exclude.lower() not in t.lower()]
    if not pool:
        examples = ", ".join(repr(t) for t in sorted(set(labels))[:5])
        raise ValueError(
            f"no archive label matches the filter (containing {include!r}, not containing {exclude!r}); "
            f"labels look like: {examples}"
        )
    return pool


@dataclasses.dataclass
class ConditionPool:
    """What composition draws conditions from: elite measures ``(N, k)`` or distinct labels.

    Attributes:
        conditioning: ``"measures"`` or ``"text"``.
        measures: ``(N, k)`` measures of the archive's elites (measure conditioning).
        labels: Distinct labels (text conditioning).
    """

    conditioning: Conditioning
    measures: np.ndarray | None = None
    labels: list[str] | None = None
    #: ``"paper"``: one sequence per trial shared by every env, measures uniform in the box ``ranges``.
    protocol: Protocol = "archive"
    #: ``(k, 2)`` lower and upper bounds of each measure (the grid's ranges); the paper protocol draws in them.
    ranges: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.protocol not in ("archive", "paper"):
            raise ValueError(f"unknown composition protocol {self.protocol!r} (expected 'archive' or 'paper')")
        if self.conditioning == "measures" and (self.measures is None or len(self.measures) == 0):
            raise ValueError("measure conditioning needs at least one elite measure to draw from")
        if self.conditioning == "text" and not self.labels:
            raise ValueError("text conditioning needs at least one label to draw from")
        if self.protocol == "paper" and self.conditioning == "measures":
            if self.ranges is None:
                raise ValueError("the paper protocol draws measures from the measure box: pass the grid's ranges")
            self.ranges = np.asarray(self.ranges, dtype=np.float64).reshape(-1, 2)

    def __len__(self) -> int:
        return len(self.measures) if self.conditioning == "measures" else len(self.labels or [])

    def draw(self, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
        """``shape = (envs, segments)`` conditions: ``shape + (k,)`` measures or ``shape`` label strings.

        Archive protocol: uniform picks of elites' measures (or distinct labels), with replacement, per env and
        segment. Paper protocol: one sequence of ``segments`` conditions (uniform in the measure box, or labels
        with replacement), the same for every env.
        """
        if self.protocol == "paper":
            envs, segments = shape
            if self.conditioning == "measures":
                lo, hi = self.ranges[:, 0], self.ranges[:, 1]
                seq = (lo + (hi - lo) * rng.random((segments, len(lo)))).astype(np.float32)
            else:
                seq = np.asarray(self.labels, dtype=object)[rng.integers(0, len(self), size=segments)]
            return np.broadcast_to(seq, (envs, *seq.shape)).copy()
        idx = rng.integers(0, len(self), size=shape)
        if self.conditioning == "measures":
            return np.asarray(self.measures, dtype=np.float32)[idx]
        return np.asarray(self.labels, dtype=object)[idx]


class ArchiveBaseline:
    """A :class:`~lightning_pdiff.models.protocols.PolicyGenerator` that answers with the archive's own elites.

    For requested measures it returns the elite nearest in measure space (L2); for a label, an elite carrying
    that label (drawn with the ``seed``, so a repeated label need not give the same elite). Composition on it
    measures what switching between the archive's policies costs, with no model error at all.

    Args:
        archive: The archive (its parameters, normalisers, measures and, for text, labels).
    """

    def __init__(self, archive: Archive) -> None:
        self.archive = archive
        self._measures = np.asarray(archive.measures, dtype=np.float64)
        self._by_label: dict[str, np.ndarray] = {}
        if archive.labels is not None:
            labels = np.asarray(archive.labels, dtype=object)
            for text in set(labels.tolist()):
                self._by_label[text] = np.flatnonzero(labels == text)

    def rows_for(self, measures: np.ndarray | None = None, texts: Sequence[str] | None = None,
                 seed: int | None = 0) -> np.ndarray:
        """Archive rows answering each condition."""
        if measures is not None:
            m = np.asarray(measures, dtype=np.float64).reshape(len(measures), -1)
            dist = ((m[:, None, :] - self._measures[None, :, :]) ** 2).sum(-1)
            return dist.argmin(axis=1)
        if texts is None:
            raise ValueError("ArchiveBaseline.generate needs measures or texts")
        rng = np.random.default_rng(seed)
        rows = []
        for text in texts:
            if text not in self._by_label:
                raise ValueError(f"no archive elite has the label {text!r}")
            rows.append(rng.choice(self._by_label[text]))
        return np.asarray(rows, dtype=np.int64)

    def generate(self, measures: np.ndarray | torch.Tensor | None = None, texts: Sequence[str] | None = None,
                 guidance_scale: float | None = None, num_steps: int | None = None, sampler: str | None = None,
                 seed: int | None = 0) -> GeneratedPolicies:
        import torch

        from lightning_pdiff.models.protocols import GeneratedPolicies

        if measures is not None and hasattr(measures, "detach"):
            measures = measures.detach().cpu().numpy()
        rows = self.rows_for(measures, texts, seed)
        take = lambda a: torch.from_numpy(np.ascontiguousarray(np.asarray(a)[rows], dtype=np.float32))  # noqa: E731
        return GeneratedPolicies(take(self.archive.params), take(self.archive.obs_mean), take(self.archive.obs_var))


# ------------------------------------------------------------------------------------------------- trials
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


# -------------------------------------------------------------------------------------------------- report
def condition_pool(archive: Archive, loaded: LoadedModel, protocol: Protocol = "archive",
                   label_filter: str | None = None, label_exclude: str | None = None,
                   conditioning: str | None = None) -> ConditionPool:
    """The conditions composition draws for ``loaded``'s model from ``archive``: its distinct labels (optionally
    filtered) for a text model, its elites' measures for a measure model. ``conditioning="text"`` draws labels
    for a measure model too (text through measures, :mod:`lightning_pdiff.models.ldm.label_prior`).

    Raises:
        ValueError: a label filter for a measure model, no label left, or another number of measures.
    """
    if (conditioning or loaded.conditioning) == "text":
        labels = label_pool(archive.labels, label_filter, label_exclude)
        return ConditionPool("text", labels=labels, protocol=protocol)
    if label_filter is not None or label_exclude is not None:
        raise ValueError(f"{loaded.path}: is conditioned on measures; --label-filter/--label-exclude need a text model")
    expected = int(loaded.model.hparams.measure_dim)
    if archive.measure_dim != expected:
        where = archive.source or "archive"
        raise ValueError(f"{where}: has {archive.measure_dim} measures but {loaded.path} was trained on {expected}")
    return ConditionPool("measures", measures=archive.measures, protocol=protocol, ranges=archive.grid.ranges)


def composition_env(archive: Archive, env: str | None = None, backend: str | None = None) -> tuple[str, str]:
    """``(env, backend)`` the episodes run in: the arguments where given, else what the archive records.

    Raises:
        ValueError: no env given or recorded, or an unknown one.
    """
    from lightning_pdiff.envs.locomotion import ENV_SPECS

    info = archive.env
    env = env or (info.name if info is not None else None)
    if env is None:
        raise ValueError(f"{archive.source or 'archive'}: does not record its env; pass --env")
    if env not in ENV_SPECS:
        raise ValueError(f"unknown env {env!r}; known: {sorted(ENV_SPECS)}")
    return env, backend or (info.backend if info is not None else "spring")


def _finite(x: float | None) -> float | None:
    """JSON has no NaN: missing or non-finite values become ``null``."""
    return None if x is None or not math.isfinite(x) else float(x)


def _rates(result: CompositionResult) -> dict[str, Any]:
    """Success rate (mean, std and per trial) and mean episode length per trial of one composition run."""
    per_trial = result.success_rate_per_trial
    return {
        "success_rate": float(per_trial.mean()),
        "success_rate_std": float(per_trial.std()),
        "success_rate_per_trial": [float(x) for x in per_trial],
        "mean_length_per_trial": [float(x) for x in result.mean_length_per_trial],
    }


def _conditions_text(pool: ConditionPool) -> str:
    if pool.protocol == "paper":
        return ("one sequence per trial, uniform in the measure box" if pool.conditioning == "measures" else
                "one sequence of distinct labels per trial")
    return "archive elite measures" if pool.conditioning == "measures" else "archive distinct labels"


def composition_report(result: CompositionResult, pool: ConditionPool, loaded: LoadedModel, *, archive: str,
                       env: str, backend: str, envs_per_trial: int, seed: int,
                       guidance_scale: float | None = None, num_steps: int | None = None, sampler: str | None = None,
                       label_filter: str | None = None, label_exclude: str | None = None, plot: str | None = None,
                       elapsed: Mapping[str, float] | None = None) -> dict[str, Any]:
    """A composition run as JSON-ready values: the results, then what defines them (model, archive, settings;
    ``None`` sampling settings are reported as the model's defaults they stand for). ``elapsed`` holds the
    ``compile`` and ``run`` seconds."""
    mem_per_segment = result.mem_per_segment()
    elapsed = elapsed or {}
    return {
        "protocol": result.protocol,
        **_rates(result),
        "num_trials": result.num_trials,
        "envs_per_trial": int(envs_per_trial),
        "segments": result.segments,
        "segment_length": result.segment_length,
        "episode_length": result.episode_length,
        "success_fraction": result.success_fraction,
        "success_steps": result.success_steps,
        "mean_episode_length": float(result.episode_lengths.mean()),
        "mean_return": _finite(result.mean_return),
        "reached_per_segment": [float(x) for x in result.reached_per_segment],
        "nonfinite_episodes": int(result.nonfinite.sum()),
        "mean_error_in_measure": _finite(result.mem()),
        "mean_error_in_measure_per_segment": None if mem_per_segment is None else [_finite(x) for x in mem_per_segment],
        "conditioning": result.conditioning,
        "conditions": _conditions_text(pool),
        "num_conditions": len(pool),
        "labels": pool.labels,
        "label_filter": label_filter,
        "label_exclude": label_exclude,
        "checkpoint": str(loaded.path),
        "checkpoint_epoch": loaded.epoch,
        "archive": str(archive),
        "env": env,
        "backend": backend,
        "deterministic_actions": True,
        "seed": int(seed),
        **loaded.model.sampling_settings(guidance_scale, num_steps, sampler),
        "plot": plot,
        "compile_s": round(elapsed.get("compile", 0.0), 2),
        "run_s": round(elapsed.get("run", 0.0), 2),
    }


def baseline_report(baseline: CompositionResult, pool: ConditionPool) -> dict[str, Any]:
    """The archive baseline's run (:class:`ArchiveBaseline`), as reported beside the model's."""
    return {
        **_rates(baseline),
        "mean_episode_length": float(baseline.episode_lengths.mean()),
        "reached_per_segment": [float(x) for x in baseline.reached_per_segment],
        "mean_error_in_measure": _finite(baseline.mem()),
        "answers": "nearest elite in measure space" if pool.conditioning == "measures" else "an elite with the label",
    }


# ---------------------------------------------------------------------------------------------------- plot
def _draw_env_panel(ax: Axes, result: CompositionResult, trial: int, env: int,
                    measure_names: Sequence[str]) -> None:
    """Requested (dashed) and achieved (solid) per-segment measures of one episode against time."""
    seg_len = result.segment_length
    edges = np.arange(result.segments + 1) * seg_len
    colours = [f"C{j}" for j in range(len(measure_names))]
    achieved = result.segment_measures[trial, env]
    for j, (name, colour) in enumerate(zip(measure_names, colours)):
        ax.stairs(achieved[:, j], edges, baseline=None, color=colour, linewidth=2, label=f"{name} achieved")
        if result.conditioning == "measures":
            ax.stairs(result.requested[trial, env, :, j], edges, baseline=None, color=colour, linestyle="--",
                      label=f"{name} requested")
    top = 1.02
    if result.conditioning == "text":
        # The requested labels sit above the contact fractions, inside the axes, staggered so long ones of
        # neighbouring segments do not overlap.
        top = 1.35
        for s in range(result.segments):
            ax.text((s + 0.5) * seg_len, 1.26 if s % 2 else 1.1, str(result.requested[trial, env, s]),
                    ha="center", va="center", fontsize=6)
    end = int(result.episode_lengths[trial, env])
    if end < result.episode_length:
        ax.axvline(end, color="k", linewidth=1, linestyle=":", label="episode ended")
    for x in edges[1:-1]:
        ax.axvline(x, color="0.85", linewidth=0.8, zorder=0)
    ax.set_xlim(0, result.episode_length)
    ax.set_ylim(-0.02, top)
    ax.set_title(f"env {env}: {'success' if result.success[trial, env] else 'failure'}", fontsize=9)
    ax.set_xlabel("step")


def _draw_summary_panel(ax: Axes, result: CompositionResult) -> None:
    """Share of episodes alive at each segment's start and, for measure models, MEM per segment."""
    s = np.arange(result.segments)
    ax.plot(s, result.reached_per_segment, marker="o", label="alive at segment start")
    mem = result.mem_per_segment()
    if mem is not None:
        ax.plot(s, mem, marker="s", label="MEM (L2) of the segment")
    ax.set_xticks(s)
    ax.set_xlabel("segment")
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"all {result.num_trials} trials", fontsize=9)
    ax.legend(fontsize=7)


def measures_over_time_figure(result: CompositionResult, *, trial: int = 0, num_envs: int = 4,
                              measure_names: Sequence[str] | None = None) -> Figure:
    """Requested vs achieved per-segment measures over time for a few episodes, plus a summary panel.

    Args:
        result: A composition run.
        trial: Which trial's episodes to show.
        num_envs: How many episodes (the first ones of the trial).
        measure_names: Names of the measures (default ``foot 0``, ``foot 1``, ...).
    """
    k = result.segment_measures.shape[-1]
    names = list(measure_names) if measure_names is not None else [f"foot {j}" for j in range(k)]
    shown = min(num_envs, result.segment_lengths.shape[1])
    fig = Figure(figsize=(3.2 * (shown + 1), 3.8), layout="constrained")
    axes = fig.subplots(1, shown + 1, squeeze=False)[0]
    for env, ax in enumerate(axes[:shown]):
        _draw_env_panel(ax, result, trial, env, names)
    axes[0].set_ylabel("contact fraction in segment")
    handles = {}
    for ax in axes[:shown]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    fig.legend(handles.values(), handles.keys(), loc="outside lower center", ncols=len(handles), fontsize=7)
    _draw_summary_panel(axes[-1], result)
    fig.suptitle(f"Composition: {result.segments} x {result.segment_length} steps, a new policy per segment "
                 f"(trial {trial})", fontsize=10)
    return fig
