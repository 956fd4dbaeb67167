"""The conditions a composition run draws: label pools, :class:`ConditionPool`, and the env it runs in."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:

    from lightning_pdiff.archive import Archive
    from lightning_pdiff.models.loading import LoadedModel


Conditioning = Literal["measures", "text"]
Protocol = Literal["archive", "paper"]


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
