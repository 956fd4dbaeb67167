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

:class:`CompositionEvaluator` (:mod:`lightning_pdiff.evaluation.compose_rollout`) is the compiled rollout, the
``composed`` variant of :mod:`lightning_pdiff.evaluation.rollout`: ``jit(vmap(envs)(scan(segments)(scan(steps))))``,
compiled once per ``(env, backend, num_envs, segments, segment_length, policy spec)`` and reused across trials. Per
segment it returns the feet-contact fractions over the steps the robot was still alive, the alive steps and the
return. Actions are deterministic (the mean action), as in the evaluator's default.
"""

# The protocol's parts, one module each: the compiled rollout, the condition pools, the archive baseline, the trials
# and their metrics, the report.
from lightning_pdiff.evaluation.compose_baseline import ArchiveBaseline
from lightning_pdiff.evaluation.compose_pools import (
    Conditioning,
    ConditionPool,
    Protocol,
    composition_env,
    condition_pool,
    label_pool,
)
from lightning_pdiff.evaluation.compose_report import baseline_report, composition_report, measures_over_time_figure
from lightning_pdiff.evaluation.compose_rollout import ComposedEpisodes, CompositionEvaluator
from lightning_pdiff.evaluation.compose_trials import CompositionResult, run_composition, run_trial, trial_rngs

__all__ = [
    "ArchiveBaseline",
    "ComposedEpisodes",
    "CompositionEvaluator",
    "CompositionResult",
    "ConditionPool",
    "Conditioning",
    "Protocol",
    "baseline_report",
    "composition_env",
    "composition_report",
    "condition_pool",
    "label_pool",
    "measures_over_time_figure",
    "run_composition",
    "run_trial",
    "trial_rngs",
]
