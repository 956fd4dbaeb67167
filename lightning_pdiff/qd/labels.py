"""Text labels for elites, from how they behave: per-foot contact, forward speed and falling.

``pdiff archive label ARCHIVE --out labels.json`` rolls every elite out (its own normaliser; the archive's env,
backend and episode length) and writes one label per elite in the research code's JSON form
(``{elite index: label}``), so a text-conditioned model can be trained on any archive this project makes.

The templates are deterministic and readable::

    [speed] <gait> <direction> [feet]     e.g. "quickly hop forward on the left foot"
    fall over                             the episode ended early (the robot fell)

- *fell*: the mean episode lasted less than ``fall_fraction`` (default 0.8, the paper's composition success
  threshold) of the episode length.
- *direction*: "forward", "backward", or "in place" when the mean speed is below ``still_speed`` m/s.
- *speed*: "slowly" / "" / "quickly" by the terciles of the forward speeds of the archive's non-falling
  forward-moving elites, so every archive gets balanced adverbs (the thresholds are stored beside the labels).
- *gait and feet*, from contact fractions: a foot is *down* above ``down`` (0.6) and *up* below ``up`` (0.2).
  One foot down, the others up: "hop ... on the <foot>"; every foot down: "shuffle ... with <all> feet down";
  every foot up: "bound"; otherwise "walk" (or "run" when quick).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

#: What each measure dimension's foot is called, per env (measure order = feet link order of the env).
FOOT_NAMES: dict[str, tuple[str, ...]] = {
    "walker2d": ("right foot", "left foot"),
    "halfcheetah": ("back foot", "front foot"),
    "hopper": ("foot",),
    "humanoid": ("right foot", "left foot"),
    "ant": ("first leg", "second leg", "third leg", "fourth leg"),
}


@dataclasses.dataclass(frozen=True)
class LabelThresholds:
    """Cut-offs of the templates (see module docstring)."""

    fall_fraction: float = 0.8
    still_speed: float = 0.1
    down: float = 0.6
    up: float = 0.2
    slow_speed: float = 0.0
    quick_speed: float = 0.0


def speed_terciles(speeds: np.ndarray, fell: np.ndarray, still_speed: float) -> tuple[float, float]:
    """The 1/3 and 2/3 quantiles of forward speed among elites that move forward without falling."""
    moving = speeds[(~fell) & (speeds > still_speed)]
    if len(moving) < 3:
        return still_speed, still_speed
    lo, hi = np.quantile(moving, [1 / 3, 2 / 3])
    return float(lo), float(hi)


def describe(env: str, measures: Sequence[float], speed: float, fell: bool, t: LabelThresholds) -> str:
    """One label from one elite's mean measures ``(k,)``, mean forward speed (m/s) and whether it fell."""
    if fell:
        return "fall over"
    names = FOOT_NAMES.get(env) or tuple(f"foot {i + 1}" for i in range(len(measures)))
    m = np.asarray(measures, dtype=np.float64)
    down, up = m > t.down, m < t.up
    if abs(speed) < t.still_speed:
        direction = "in place"
    else:
        direction = "forward" if speed > 0 else "backward"
    adverb = ""
    if direction == "forward":
        adverb = "slowly" if speed < t.slow_speed else ("quickly" if speed > t.quick_speed else "")
    if len(m) > 1 and down.sum() == 1 and up.sum() == len(m) - 1:
        phrase = f"hop {direction} on the {names[int(np.argmax(m))]}"
    elif down.all():
        phrase = f"shuffle {direction} with {'both' if len(m) == 2 else 'all'} feet down" if len(m) > 1 else f"shuffle {direction}"
    elif up.all():
        phrase = f"bound {direction}"
    else:
        phrase = f"{'run' if adverb == 'quickly' else 'walk'} {direction}"
    return f"{adverb} {phrase}".strip()


def label_behaviours(
    env: str,
    measures: np.ndarray,
    speeds: np.ndarray,
    lengths: np.ndarray,
    episode_length: int,
    thresholds: LabelThresholds | None = None,
) -> tuple[list[str], LabelThresholds]:
    """Labels for a whole archive.

    Args:
        env: Env name (for foot names).
        measures: ``(N, k)`` mean contact fractions.
        speeds: ``(N,)`` mean forward speed (m/s) up to the first done.
        lengths: ``(N,)`` mean episode length.
        episode_length: The archive's episode length.
        thresholds: Cut-offs; the speed terciles are computed from the archive when left at 0.

    Returns:
        The labels and the thresholds used.
    """
    t = thresholds or LabelThresholds()
    fell = np.asarray(lengths) < t.fall_fraction * episode_length
    if t.slow_speed == 0.0 and t.quick_speed == 0.0:
        lo, hi = speed_terciles(np.asarray(speeds), fell, t.still_speed)
        t = dataclasses.replace(t, slow_speed=lo, quick_speed=hi)
    labels = [describe(env, m, float(s), bool(f), t) for m, s, f in zip(measures, speeds, fell)]
    return labels, t


def label_archive(archive, episodes: int = 4, batch_size: int = 64, seed: int = 0,
                  thresholds: LabelThresholds | None = None) -> tuple[list[str], LabelThresholds]:
    """Roll out every elite (its own normaliser, the archive's env/backend/episode length) and label it.

    Args:
        archive: An :class:`~lightning_pdiff.archive.Archive` that can be replayed on current Brax.
        episodes: Episodes per elite.
        batch_size: Policies per compiled evaluator call.
        seed: Reset-key seed (used for every elite).
        thresholds: Template cut-offs (speed terciles computed from the archive by default).
    """
    from lightning_pdiff.archive import ArchiveError
    from lightning_pdiff.envs import check_archive_fits, get_env_spec
    from lightning_pdiff.evaluation.evaluator import Evaluator

    if archive.env is None:
        raise ArchiveError(f"{archive.source}: records no env, so its elites cannot be rolled out for labels")
    check_archive_fits(archive, get_env_spec(archive.env.name))
    env = archive.env
    ev = Evaluator(env.name, archive.spec, num_policies=min(batch_size, len(archive)), num_episodes=episodes,
                   episode_length=env.episode_length, backend=env.backend)
    res = ev.evaluate(np.asarray(archive.params), archive.obs_mean, archive.obs_var, seed=seed)
    measures = np.nan_to_num(res.measures, nan=0.0)
    speeds = np.nan_to_num(res.forward_speed, nan=0.0)
    lengths = np.where(res.nonfinite, 0.0, res.episode_lengths.mean(1))
    return label_behaviours(env.name, measures, speeds, lengths, env.episode_length, thresholds)
