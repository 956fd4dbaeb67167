"""Text labels for elites, from how they behave: per-foot contact, forward speed, torso posture and falling.

``pdiff archive label ARCHIVE --out labels.json`` rolls every elite out (its own normaliser; the archive's env,
backend and episode length) and writes one label per elite in the research code's JSON form
(``{elite index: label}``), so a text-conditioned model can be trained on any archive this project makes.
``--from-json HAND.json`` instead takes hand-written labels for some elites and gives every other elite the
label of its nearest labelled elite in measure space (the research code's notebook did this for humanoid).

A label describes a *behaviour class*, :class:`Behaviour`: five measured features, each cut into a few words.

- *fall*: "fall over" when the mean episode lasted less than ``early_fall`` (0.3) of the episode length,
  "stumble and fall" below ``fall_fraction`` (0.8, the paper's composition threshold), else it stands.
- *direction*: "forward", "backward", or "in place" when the mean speed is below ``still_speed`` m/s.
- *speed* (forward movers): "very slowly", "slowly", "", "quickly", "very quickly" by the quintiles of the
  forward speeds of the archive's non-falling forward-moving elites, so every archive gets balanced adverbs.
- *gait*, from each foot's contact fraction: *up* below ``up`` (0.2), *down* above ``down`` (0.6), *light*
  between. Two feet: both up "leap", both down "shuffle with both feet down", both light "walk" ("run" when
  quick), one down and the other up "hop on the <foot>", one down and the other light "limp, leaning on the
  <foot>", one light and the other up "skip on the <foot>". Other foot counts: hop / shuffle / bound / walk.
- *posture*: the torso's mean height by terciles ("crouched" / - / "upright") and its mean pitch by terciles
  ("leaning forward" / - / "leaning back"), among the archive's non-falling elites.

Two levels of detail (``level``): ``fine``, all of the above (on the 1000-step walker2d archive, 167 classes, and
29% of the archive's own elites miss their label when re-rolled), and ``coarse``, closer to the paper's
hand-written labels: direction, speed by *terciles* ("slowly", -, "quickly") and gait, no posture. The level is
recorded in the thresholds file (``speed_edges`` has 4 numbers for fine, 2 for coarse), so scoring reads it back.

Each class has three paraphrases (``TEMPLATES``), e.g. "quickly hop forward on the left foot, crouched",
"hopping forward on the left foot quickly, crouched" and "move forward quickly by hopping on the left foot,
crouched"; an elite gets one of them (fixed by its index), so a text encoder sees several phrasings of each
behaviour and has to learn what they mean, not the strings. :func:`behaviour_of` maps any label this module
writes back to its class, which is how label accuracy is scored (the class of a rollout's behaviour against
the class of the requested label). :func:`vocabulary` lists every label of an env.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: What each measure dimension's foot is called, per env (measure order = feet link order of the env).
FOOT_NAMES: dict[str, tuple[str, ...]] = {
    "walker2d": ("right foot", "left foot"),
    "halfcheetah": ("back foot", "front foot"),
    "hopper": ("foot",),
    "humanoid": ("right foot", "left foot"),
    "ant": ("first leg", "second leg", "third leg", "fourth leg"),
}

SPEEDS = ("very slowly", "slowly", "", "quickly", "very quickly")
#: The speed words of the coarse level (terciles).
COARSE_SPEEDS = ("slowly", "", "quickly")
#: The levels of detail of a label (module docstring).
LEVELS = ("fine", "coarse")
HEIGHTS = ("crouched", "", "upright")
PITCHES = ("leaning forward", "", "leaning back")
DIRECTIONS = ("forward", "backward", "in place")
FALLS = ("", "stumble and fall", "fall over")

#: The paraphrases of one class: ``{adverb} {verb} {direction}{feet}``, ``{ing} {direction}{feet} {adverb}``
#: and ``move {direction} {adverb} by {ing}{feet}``, each followed by the posture.
TEMPLATES = (
    "{adverb} {verb} {direction}{feet}{posture}",
    "{ing} {direction}{feet} {adverb}{posture}",
    "move {direction} {adverb} by {ing}{feet}{posture}",
)


@dataclasses.dataclass(frozen=True)
class LabelThresholds:
    """Cut-offs of the vocabulary (see module docstring); the quantiles are computed from the archive."""

    fall_fraction: float = 0.8
    early_fall: float = 0.3
    still_speed: float = 0.1
    down: float = 0.6
    up: float = 0.2
    #: Forward-speed quintile edges (4 numbers, m/s).
    speed_edges: tuple[float, ...] = ()
    #: Torso height tercile edges (2 numbers, m).
    height_edges: tuple[float, ...] = ()
    #: Torso pitch tercile edges (2 numbers, radians, positive nose down).
    pitch_edges: tuple[float, ...] = ()
    #: ``"fine"`` (speed quintiles and posture) or ``"coarse"`` (speed terciles, no posture).
    level: str = "fine"

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"label level must be one of {LEVELS}, got {self.level!r}")

    @property
    def speed_words(self) -> tuple[str, ...]:
        return COARSE_SPEEDS if self.level == "coarse" else SPEEDS


@dataclasses.dataclass(frozen=True, order=True)
class Behaviour:
    """One behaviour class: what a label says, whatever its phrasing."""

    fall: str
    direction: str
    speed: str
    gait: tuple[str, ...]
    height: str
    pitch: str


#: The class of every episode that ends early ("fall over"), whatever it did before.
FALL_OVER = Behaviour(FALLS[2], "", "", (), "", "")


def _gait(m: np.ndarray, t: LabelThresholds) -> tuple[str, ...]:
    """Per-foot contact level: ``"up"``, ``"light"`` or ``"down"``."""
    return tuple("down" if x > t.down else ("up" if x < t.up else "light") for x in m)


def _gait_words(env: str, gait: tuple[str, ...], quick: bool) -> tuple[str, str, str]:
    """``(verb, -ing form, feet phrase)`` of a contact pattern."""
    names = FOOT_NAMES.get(env) or tuple(f"foot {i + 1}" for i in range(len(gait)))
    if len(gait) == 2:
        a, b = gait
        if a == b:
            return {"up": ("leap", "leaping", ""), "down": ("shuffle", "shuffling", " with both feet down"),
                    "light": ("run", "running", "") if quick else ("walk", "walking", "")}[a]
        pair = {("down", "up"): ("hop", "hopping", " on the {}"), ("down", "light"): ("limp", "limping",
                ", leaning on the {}"), ("light", "up"): ("skip", "skipping", " on the {}")}
        for (hi, lo), (verb, ing, feet) in pair.items():
            if (a, b) == (hi, lo):
                return verb, ing, feet.format(names[0])
            if (b, a) == (hi, lo):
                return verb, ing, feet.format(names[1])
    down = [g == "down" for g in gait]
    if len(gait) > 1 and sum(down) == 1 and all(g == "up" for g, d in zip(gait, down) if not d):
        return "hop", "hopping", f" on the {names[down.index(True)]}"
    if all(down):
        return ("shuffle", "shuffling", " with all feet down") if len(gait) > 1 else ("shuffle", "shuffling", "")
    if all(g == "up" for g in gait):
        return "bound", "bounding", ""
    return ("run", "running", "") if quick else ("walk", "walking", "")


def _bin(value: float, edges: Sequence[float], words: Sequence[str]) -> str:
    return words[int(np.searchsorted(np.asarray(edges), value, side="right"))] if len(edges) else ""


def classify(env: str, measures: Sequence[float], speed: float, length_fraction: float, height: float,
             pitch: float, t: LabelThresholds) -> Behaviour:
    """The :class:`Behaviour` of one elite: mean measures ``(k,)``, forward speed (m/s), mean episode length as a
    fraction of the episode, mean torso height (m) and pitch (rad)."""
    m = np.asarray(measures, dtype=np.float64)
    if length_fraction < t.early_fall:
        return FALL_OVER  # too short an episode to say how it moved
    fall = FALLS[1] if length_fraction < t.fall_fraction else ""
    direction = "in place" if abs(speed) < t.still_speed else ("forward" if speed > 0 else "backward")
    adverb = _bin(speed, t.speed_edges, t.speed_words) if direction == "forward" else ""
    posture = ("", "") if fall or t.level == "coarse" else (_bin(height, t.height_edges, HEIGHTS),
                                                            _bin(pitch, t.pitch_edges, PITCHES))
    return Behaviour(fall, direction, adverb, _gait(m, t), *posture)


def phrase(env: str, b: Behaviour, variant: int = 0) -> str:
    """The text of a behaviour class in paraphrase ``variant`` (0, 1 or 2)."""
    if b == FALL_OVER:
        return "fall over"
    verb, ing, feet = _gait_words(env, b.gait, quick=b.speed in ("quickly", "very quickly"))
    posture = ", ".join(p for p in (b.height, b.pitch) if p)
    text = TEMPLATES[variant % len(TEMPLATES)].format(
        adverb=b.speed, verb=verb, ing=ing, direction=b.direction, feet=feet,
        posture=f", {posture}" if posture else "")
    text = " ".join(text.split())  # empty adverbs leave double spaces
    text = text.replace(" ,", ",")
    return f"{text}, then {b.fall}" if b.fall else text


def vocabulary(env: str) -> dict[str, Behaviour]:
    """Every label this module can write for ``env`` (every paraphrase of every class), with its class."""
    k = len(FOOT_NAMES.get(env, ("", "")))
    out: dict[str, Behaviour] = {"fall over": FALL_OVER}
    for fall, direction, gait in itertools.product(FALLS[:2], DIRECTIONS, itertools.product(("up", "light", "down"),
                                                                                             repeat=k)):
        speeds = SPEEDS if direction == "forward" else ("",)
        postures = [("", "")] if fall else list(itertools.product(HEIGHTS, PITCHES))
        for speed, (height, pitch) in itertools.product(speeds, postures):
            b = Behaviour(fall, direction, speed, gait, height, pitch)
            for variant in range(len(TEMPLATES)):
                out.setdefault(phrase(env, b, variant), b)
    return out


def behaviour_of(env: str, label: str) -> Behaviour | None:
    """The class of a label this module wrote (``None`` for any other text, e.g. a hand-written label)."""
    return _vocabulary_cached(env).get(label)


_VOCABULARIES: dict[str, dict[str, Behaviour]] = {}


def _vocabulary_cached(env: str) -> dict[str, Behaviour]:
    if env not in _VOCABULARIES:
        _VOCABULARIES[env] = vocabulary(env)
    return _VOCABULARIES[env]


def fit_thresholds(speeds: np.ndarray, length_fraction: np.ndarray, heights: np.ndarray, pitches: np.ndarray,
                   t: LabelThresholds | None = None) -> LabelThresholds:
    """The archive's quantile edges: speed quintiles (terciles at the coarse level) of non-falling forward movers,
    height and pitch terciles of non-falling elites (none at the coarse level; edges already set in ``t`` are
    kept)."""
    t = t or LabelThresholds()
    coarse = t.level == "coarse"
    standing = np.asarray(length_fraction) >= t.fall_fraction
    moving = np.asarray(speeds)[standing & (np.asarray(speeds) > t.still_speed)]

    def edges(values: np.ndarray, qs: Sequence[float]) -> tuple[float, ...]:
        values = values[np.isfinite(values)]
        return tuple(float(x) for x in np.quantile(values, qs)) if len(values) >= len(qs) + 1 else ()

    return dataclasses.replace(
        t,
        speed_edges=t.speed_edges or edges(moving, [1 / 3, 2 / 3] if coarse else [0.2, 0.4, 0.6, 0.8]),
        height_edges=() if coarse else t.height_edges or edges(np.asarray(heights)[standing], [1 / 3, 2 / 3]),
        pitch_edges=() if coarse else t.pitch_edges or edges(np.asarray(pitches)[standing], [1 / 3, 2 / 3]),
    )


def thresholds_path(labels_path: str | Path) -> Path:
    """Where ``pdiff archive label`` writes the thresholds of ``labels_path`` (``x.json`` -> ``x.thresholds.json``)."""
    return Path(labels_path).with_suffix(".thresholds.json")


def read_thresholds(path: str | Path) -> LabelThresholds:
    """The :class:`LabelThresholds` that ``pdiff archive label`` wrote to ``path``.

    Raises:
        ValueError: the file is not a thresholds file (e.g. it records propagated hand-written labels, which
            have no thresholds), naming the file.
    """
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read label thresholds ({e})") from e
    names = {f.name for f in dataclasses.fields(LabelThresholds)}
    if not isinstance(data, dict) or not data or set(data) - names:
        raise ValueError(f"{path}: not a label thresholds file (expected the keys {sorted(names)})")
    try:
        return LabelThresholds(**{k: tuple(v) if isinstance(v, list) else (v if k == "level" else float(v))
                                  for k, v in data.items()})
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a label thresholds file ({e})") from e


def label_behaviours(env: str, measures: np.ndarray, speeds: np.ndarray, lengths: np.ndarray, episode_length: int,
                     heights: np.ndarray | None = None, pitches: np.ndarray | None = None,
                     thresholds: LabelThresholds | None = None,
                     ) -> tuple[list[str], list[Behaviour], LabelThresholds]:
    """Labels for a whole archive.

    Args:
        env: Env name (for foot names).
        measures: ``(N, k)`` mean contact fractions.
        speeds: ``(N,)`` mean forward speed (m/s) up to the first done.
        lengths: ``(N,)`` mean episode length.
        episode_length: The archive's episode length.
        heights: ``(N,)`` mean torso height (None: no height words).
        pitches: ``(N,)`` mean torso pitch (None: no pitch words).
        thresholds: Cut-offs; quantile edges left empty are computed from these elites.

    Returns:
        One label per elite (paraphrase ``i % 3`` for elite ``i``), their classes, and the thresholds used.
    """
    n = len(speeds)
    frac = np.asarray(lengths, dtype=np.float64) / episode_length
    h = np.full(n, np.nan) if heights is None else np.asarray(heights, dtype=np.float64)
    p = np.full(n, np.nan) if pitches is None else np.asarray(pitches, dtype=np.float64)
    t = fit_thresholds(np.asarray(speeds), frac, h, p, thresholds)
    classes = [classify(env, m, float(s), float(f), float(hh), float(pp), t)
               for m, s, f, hh, pp in zip(measures, speeds, frac, h, p)]
    return [phrase(env, b, i) for i, b in enumerate(classes)], classes, t


def rollout_features(archive: Any, episodes: int = 4, batch_size: int = 64, seed: int = 0,
                     params: np.ndarray | None = None, obs_mean: np.ndarray | None = None,
                     obs_var: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Roll out the archive's elites (or the given policies, in the archive's env) and return the labelling
    features: ``measures``, ``speeds``, ``lengths``, ``heights``, ``pitches`` (one row per policy)."""
    from lightning_pdiff.archive import ArchiveError
    from lightning_pdiff.envs import check_archive_fits, get_env_spec
    from lightning_pdiff.evaluation.evaluator import Evaluator

    if archive.env is None:
        raise ArchiveError(f"{archive.source}: records no env, so its elites cannot be rolled out for labels")
    check_archive_fits(archive, get_env_spec(archive.env.name))
    env = archive.env
    params = np.asarray(archive.params) if params is None else params
    obs_mean = archive.obs_mean if obs_mean is None else obs_mean
    obs_var = archive.obs_var if obs_var is None else obs_var
    ev = Evaluator(env.name, archive.spec, num_policies=min(batch_size, len(params)), num_episodes=episodes,
                   episode_length=env.episode_length, backend=env.backend, posture=True)
    res = ev.evaluate(params, obs_mean, obs_var, seed=seed)
    return {
        "measures": np.nan_to_num(res.measures, nan=0.0),
        "speeds": np.nan_to_num(res.forward_speed, nan=0.0),
        "lengths": np.where(res.nonfinite, 0.0, res.episode_lengths.mean(1)),
        "heights": np.nanmean(res.torso_height, axis=1),
        "pitches": np.nanmean(res.torso_pitch, axis=1),
    }


def label_archive(archive: Any, episodes: int = 4, batch_size: int = 64, seed: int = 0,
                  thresholds: LabelThresholds | None = None, level: str = "fine") -> tuple[list[str], LabelThresholds]:
    """Roll out every elite (its own normaliser, the archive's env/backend/episode length) and label it.

    Args:
        archive: An :class:`~lightning_pdiff.archive.Archive` that can be replayed on current Brax.
        episodes: Episodes per elite.
        batch_size: Policies per compiled evaluator call.
        seed: Reset-key seed (used for every elite).
        thresholds: Cut-offs (quantile edges computed from the archive by default).
        level: ``"fine"`` or ``"coarse"`` (module docstring); ignored when ``thresholds`` is given.
    """
    thresholds = thresholds or LabelThresholds(level=level)
    f = rollout_features(archive, episodes, batch_size, seed)
    labels, _, t = label_behaviours(archive.env.name, f["measures"], f["speeds"], f["lengths"],
                                    archive.env.episode_length, f["heights"], f["pitches"], thresholds)
    return labels, t


def propagate_labels(measures: np.ndarray, given: Mapping[int, str]) -> list[str]:
    """Every elite's label from hand-written labels of some: elite ``i`` gets the label of the labelled elite
    nearest to it in measure space (L2; a labelled elite keeps its own).

    Args:
        measures: ``(N, k)`` the archive's measures.
        given: ``{elite index: label}`` for at least one elite.

    Raises:
        ValueError: no labels, or an index outside the archive.
    """
    if not given:
        raise ValueError("no hand-written labels to propagate")
    idx = np.asarray(sorted(given), dtype=np.int64)
    if idx.min() < 0 or idx.max() >= len(measures):
        raise ValueError(f"label indices must lie in [0, {len(measures)}), got {int(idx.min())}..{int(idx.max())}")
    m = np.asarray(measures, dtype=np.float64)
    dist = ((m[:, None, :] - m[idx][None, :, :]) ** 2).sum(-1)
    nearest = idx[dist.argmin(axis=1)]
    return [given[int(j)] for j in nearest]
