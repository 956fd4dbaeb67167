"""Label accuracy of a text-conditioned model: does the policy made for a label do what the label says?

For every requested label, roll the generated policy out, describe its behaviour with the same labeller and the
same thresholds that labelled the archive (:mod:`lightning_pdiff.qd.labels`), and count a hit when the
behaviour's class equals the requested label's class (paraphrases of one class are the same request). The same
figure for the archive's own elites, re-rolled with other reset keys against their stored labels, is the noise
floor: how often the labeller itself gives an elite its label back.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np
import torch

from lightning_pdiff.qd.labels import LabelThresholds, behaviour_of, label_behaviours, phrase, rollout_features

if TYPE_CHECKING:
    from lightning_pdiff.archive import Archive
    from lightning_pdiff.evaluation.rollout_cache import RolloutCache

#: Added to the seed for the noise floor's reset keys (disjoint from the generated policies' keys).
LABEL_NOISE_SEED_OFFSET = 2_000_003

#: The labelling features :func:`rollout_features` returns (what a cache entry must hold).
FEATURES = ("measures", "speeds", "lengths", "heights", "pitches")


def check_scorable(env: str, labels: Sequence[str], where: str) -> None:
    """Refuse labels the labeller never writes (e.g. hand-written ones): their class is unknown, so they cannot be
    scored. ``where`` names the labels file in the message."""
    unknown = sorted({label for label in labels if behaviour_of(env, label) is None})
    if unknown:
        raise ValueError(f"{where}: {len(unknown)} labels the labeller never writes, e.g. {unknown[0]!r}; label "
                         "accuracy needs labels from `pdiff archive label` (or pass --label-episodes 0)")


def label_hits(archive: Archive, requested: Sequence[str], features: dict[str, np.ndarray],
               thresholds: LabelThresholds) -> tuple[np.ndarray, list[str]]:
    """``(hit per policy, label each policy's behaviour gets)`` for policies rolled out to ``features``."""
    env = archive.env.name
    check_scorable(env, requested, "the requested labels")
    got, classes, _ = label_behaviours(env, features["measures"], features["speeds"], features["lengths"],
                                       archive.env.episode_length, features["heights"], features["pitches"],
                                       thresholds)
    wanted = [behaviour_of(env, label) for label in requested]
    return np.array([c == w for c, w in zip(classes, wanted)]), got


def accuracy_summary(env: str, requested: Sequence[str], hits: np.ndarray) -> dict[str, object]:
    """Overall share of hits and, per requested behaviour class (named by its first paraphrase), share and count."""
    per: dict[str, list[bool]] = defaultdict(list)
    for label, hit in zip(requested, hits):
        per[phrase(env, behaviour_of(env, label), 0)].append(bool(hit))
    return {
        "accuracy": float(np.mean(hits)) if len(hits) else float("nan"),
        "per_label": {k: {"accuracy": float(np.mean(v)), "count": len(v)} for k, v in sorted(per.items())},
    }


def archive_features(archive: Archive, episodes: int, batch_size: int, seed: int,
                     cache: RolloutCache | None = None) -> dict[str, np.ndarray]:
    """:func:`rollout_features` of the archive's own elites, read from ``cache`` when it holds them.

    They do not depend on the model, so every labelled reconstruct run after the first on one archive skips this
    pass. The key covers the elites' bytes, the rollout settings, the seed and the platform (as for fidelity's
    passes); the thresholds are applied after, so relabelling never invalidates an entry.
    """
    if cache is None or archive.env is None:  # no env: rollout_features refuses, naming the file
        return rollout_features(archive, episodes, batch_size, seed)
    from lightning_pdiff.evaluation.fidelity import archive_policies
    from lightning_pdiff.evaluation.rollout_cache import rollout_key

    env = archive.env
    settings = SimpleNamespace(_key=("label_features", env.name, env.backend, env.episode_length, int(episodes),
                                     int(batch_size)))
    key = rollout_key(settings, archive_policies(archive), seed)
    hit = cache.get(key)
    if hit is not None and all(name in hit for name in FEATURES):
        return {name: hit[name] for name in FEATURES}
    features = rollout_features(archive, episodes, batch_size, seed)
    cache.put(key, features)
    return features


def label_accuracy(archive: Archive, labels: Sequence[str], thresholds: LabelThresholds,
                   policies: tuple[torch.Tensor, torch.Tensor, torch.Tensor], episodes: int = 4, seed: int = 0,
                   batch_size: int = 64, cache: RolloutCache | None = None) -> dict[str, object]:
    """Label accuracy of ``policies`` (one per elite, made for ``labels[i]``) and of the archive's own elites
    (their rollouts read from ``cache`` when given and held there).

    Returns:
        ``label_accuracy``, ``label_accuracy_per_label``, ``noise_floor_label_accuracy``,
        ``noise_floor_label_accuracy_per_label``, ``label_episodes``: JSON-ready.
    """
    if len(labels) != len(archive) or len(policies[0]) != len(archive):
        raise ValueError(f"need one label and one policy per elite ({len(archive)}), got {len(labels)} labels "
                         f"and {len(policies[0])} policies")
    env = archive.env.name
    check_scorable(env, labels, "the requested labels")  # before any rollout
    params, mean, var = (np.ascontiguousarray(t.detach().cpu().float().numpy()) for t in policies)
    gen = rollout_features(archive, episodes, batch_size, seed, params=params, obs_mean=mean, obs_var=var)
    hits, _ = label_hits(archive, labels, gen, thresholds)
    own = archive_features(archive, episodes, batch_size, seed + LABEL_NOISE_SEED_OFFSET, cache)
    floor, _ = label_hits(archive, labels, own, thresholds)
    g, f = accuracy_summary(env, labels, hits), accuracy_summary(env, labels, floor)
    return {
        "label_accuracy": g["accuracy"],
        "label_accuracy_per_label": g["per_label"],
        "noise_floor_label_accuracy": f["accuracy"],
        "noise_floor_label_accuracy_per_label": f["per_label"],
        "label_episodes": episodes,
    }
