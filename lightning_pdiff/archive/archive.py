"""The in-memory archive: elites' parameters, measures, objectives and observation normalisers.

An :class:`Archive` is plain arrays plus the facts needed to use them (policy layout, measure grid, the env the
elites were evaluated in). Readers in :mod:`lightning_pdiff.archive.formats` build it from files; everything
downstream (data modules, evaluation) reads it and never reaches back to the file.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from lightning_pdiff.archive.spec import PolicySpec

#: Per-step QD-score offsets used by PPGA/QDax: ``qd_score = sum(objective + offset * traj_length)``.
QD_OFFSETS_PER_STEP: dict[str, float] = {
    "ant": 3.24,
    "humanoid": 0.0,
    "halfcheetah": 9.231,
    "hopper": 0.9,
    "walker2d": 1.413,
}

#: Grids used by PPGA and the paper (bounds [0, 1] per measure).
DEFAULT_GRID_DIMS: dict[str, tuple[int, ...]] = {
    "humanoid": (50, 50),
    "walker2d": (50, 50),
    "halfcheetah": (50, 50),
    "hopper": (50,),
    "ant": (10, 10, 10, 10),
}


#: Observation, action and measure sizes of each env's policies on current Brax (brax 0.14.2; one measure per foot).
#: The envs' registry, :data:`lightning_pdiff.envs.ENV_SPECS`, takes its sizes from here, and tests/test_envs.py
#: checks them against the built envs; kept here so that reading an archive needs neither Brax nor JAX.
ENV_SHAPES: dict[str, tuple[int, int, int]] = {
    "walker2d": (17, 6, 2),
    "halfcheetah": (17, 6, 2),
    "hopper": (11, 3, 1),
    "humanoid": (244, 17, 2),
    "ant": (27, 8, 4),
}

#: The same sizes on Brax v1 (the backend ``brax-v1``: PPGA's archives), whose observations differ.
BRAX_V1_ENV_SHAPES: dict[str, tuple[int, int, int]] = {
    "walker2d": (17, 6, 2),
    "halfcheetah": (18, 6, 2),
    "ant": (87, 8, 4),
    "humanoid": (227, 17, 2),
}


def qd_score(
    objectives: Any,
    traj_lengths: Any | None = None,
    offset_per_step: float | None = None,
    convention: Literal["ppga", "pyribs"] = "ppga",
    pyribs_offset: float = 0.0,
) -> float:
    """The QD score of a set of elites (one objective per filled cell): the one definition in the package.

    :meth:`Archive.qd_score`, the reconstruction metrics (:func:`lightning_pdiff.evaluation.metrics.qd_score`
    is this function), the rollout callback and the QD generator all call it.

    Args:
        objectives: ``(E,)`` elite objectives (array, sequence or CPU tensor).
        traj_lengths: ``(E,)`` episode lengths behind them (``"ppga"`` with a non-zero offset only).
        offset_per_step: ``"ppga"``: per-step offset, e.g. ``QD_OFFSETS_PER_STEP[env]``; required.
        convention: ``"ppga"``: ``sum(objective + offset_per_step * traj_length)``. ``"pyribs"``:
            ``sum(objective - pyribs_offset)`` (pyribs' ``qd_score_offset``).
        pyribs_offset: Offset subtracted per elite in the pyribs convention.

    Raises:
        ValueError: unknown convention, non-finite objectives, or a PPGA score without the offset, or with a
            non-zero offset but no trajectory lengths.
    """
    obj = _float64(objectives)
    if not np.isfinite(obj).all():
        raise ValueError("QD score needs finite elite objectives")
    if convention == "pyribs":
        return float(np.sum(obj - pyribs_offset))
    if convention != "ppga":
        raise ValueError(f"unknown QD-score convention {convention!r} (expected 'ppga' or 'pyribs')")
    if offset_per_step is None:
        raise ValueError("PPGA QD score needs offset_per_step (e.g. QD_OFFSETS_PER_STEP[env_name])")
    if traj_lengths is None:
        if offset_per_step != 0.0:
            raise ValueError("PPGA QD score with a non-zero offset needs trajectory lengths")
        return float(obj.sum())
    lengths = _float64(traj_lengths)
    if lengths.shape != obj.shape:
        raise ValueError(f"traj_lengths {lengths.shape} and objectives {obj.shape} differ in shape")
    return float(np.sum(obj + offset_per_step * lengths))


def _float64(x: Any) -> np.ndarray:
    """``x`` as a flat float64 array (a torch tensor is detached first; ``archive`` does not import torch)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64).ravel()


class ArchiveError(ValueError):
    """A file or array that cannot be used as an archive. The message names the file and the problem."""


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """A regular grid over measure space (pyribs ``GridArchive`` semantics)."""

    dims: tuple[int, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "dims", tuple(int(d) for d in self.dims))
        object.__setattr__(self, "lower", tuple(float(x) for x in self.lower))
        object.__setattr__(self, "upper", tuple(float(x) for x in self.upper))
        if not (len(self.dims) == len(self.lower) == len(self.upper)) or not self.dims:
            raise ValueError(f"grid dims {self.dims} and bounds {self.lower}/{self.upper} disagree")
        if any(d <= 0 for d in self.dims) or any(u <= lo for lo, u in zip(self.lower, self.upper)):
            raise ValueError(f"invalid grid: dims {self.dims}, bounds {self.lower}..{self.upper}")

    @classmethod
    def unit(cls, dims: Sequence[int]) -> GridSpec:
        """A grid with bounds [0, 1] in every dimension."""
        return cls(tuple(dims), (0.0,) * len(dims), (1.0,) * len(dims))

    @property
    def measure_dim(self) -> int:
        return len(self.dims)

    @property
    def num_cells(self) -> int:
        return int(np.prod(self.dims))

    @property
    def ranges(self) -> list[tuple[float, float]]:
        return list(zip(self.lower, self.upper))

    def cell_index(self, measures: np.ndarray) -> np.ndarray:
        """Flat cell index of each row of ``measures`` ``(N, k)``; values outside the bounds go to edge cells."""
        m = np.asarray(measures, dtype=np.float64)
        lo, up, dims = np.asarray(self.lower), np.asarray(self.upper), np.asarray(self.dims)
        # pyribs' GridArchive formula exactly (epsilon before dividing by the range, truncation toward zero),
        # so a measure on a cell boundary lands in the same cell as in pyribs.
        idx = ((dims * (m - lo) + 1e-6) / (up - lo)).astype(np.int64)
        idx = np.clip(idx, 0, dims - 1)
        return np.ravel_multi_index(tuple(idx.T), self.dims)

    def to_dict(self) -> dict[str, Any]:
        return {"dims": list(self.dims), "lower": list(self.lower), "upper": list(self.upper)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GridSpec:
        return cls(tuple(d["dims"]), tuple(d["lower"]), tuple(d["upper"]))


@dataclasses.dataclass(frozen=True)
class EnvInfo:
    """The environment an archive's elites were evaluated in.

    ``backend`` is a Brax pipeline (``spring``, ``generalized``, ...) or ``brax-v1`` for PPGA's archives, which
    can be trained on but not replayed on current Brax.
    """

    name: str
    backend: str = "spring"
    episode_length: int = 1000

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EnvInfo:
        return cls(str(d["name"]), str(d.get("backend", "spring")), int(d.get("episode_length", 1000)))


@dataclasses.dataclass
class Archive:
    """A QD archive of policies.

    Attributes:
        params: ``(N, num_params)`` float32 flat PPGA-layout parameters (may be a read-only memory map).
        measures: ``(N, k)`` float32 behaviour descriptors.
        objectives: ``(N,)`` float32 returns.
        obs_mean: ``(N, obs_dim)`` float32 observation-normaliser means, one per elite.
        obs_var: ``(N, obs_dim)`` float32 observation-normaliser variances.
        spec: Layout of every policy.
        grid: The measure grid the archive was built on.
        env: Environment the elites were evaluated in (``None`` if unknown).
        traj_lengths: ``(N,)`` episode lengths behind each objective, if known.
        labels: One text label per elite, if any.
        extras: Other per-elite arrays (first axis ``N``), e.g. the seed each elite was evaluated with.
        metadata: JSON-serialisable facts about how the archive was made.
        source: Where it was read from (used in error messages).
    """

    params: np.ndarray
    measures: np.ndarray
    objectives: np.ndarray
    obs_mean: np.ndarray
    obs_var: np.ndarray
    spec: PolicySpec
    grid: GridSpec
    env: EnvInfo | None = None
    traj_lengths: np.ndarray | None = None
    labels: list[str] | None = None
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    source: str | None = None

    def __post_init__(self) -> None:
        n = len(self.params)
        where = self.source or "archive"

        def check(name: str, arr: np.ndarray | None, shape: tuple[int, ...]) -> None:
            if arr is not None and tuple(arr.shape) != shape:
                raise ArchiveError(f"{where}: {name} has shape {tuple(arr.shape)}, expected {shape}")

        if self.params.ndim != 2:
            raise ArchiveError(f"{where}: params must be 2-D (elites, parameters), got shape {self.params.shape}")
        if self.params.shape[1] != self.spec.num_params:
            raise ArchiveError(
                f"{where}: solutions have length {self.params.shape[1]}, but {self.spec.describe()} "
                f"has {self.spec.num_params} parameters"
            )
        check("measures", self.measures, (n, self.grid.measure_dim))
        check("objectives", self.objectives, (n,))
        check("obs_mean", self.obs_mean, (n, self.spec.obs_dim))
        check("obs_var", self.obs_var, (n, self.spec.obs_dim))
        check("traj_lengths", self.traj_lengths, (n,))
        if self.labels is not None and len(self.labels) != n:
            raise ArchiveError(f"{where}: {len(self.labels)} labels for {n} elites")
        for k, v in self.extras.items():
            if len(v) != n:
                raise ArchiveError(f"{where}: extra field {k!r} has {len(v)} rows for {n} elites")

    # ------------------------------------------------------------ properties
    def __len__(self) -> int:
        return len(self.params)

    @property
    def measure_dim(self) -> int:
        return self.grid.measure_dim

    @property
    def nbytes(self) -> int:
        """Bytes held by the numeric arrays (as float32, whatever the on-disk dtype)."""
        arrays = [self.params, self.measures, self.objectives, self.obs_mean, self.obs_var, self.traj_lengths]
        return int(sum(a.size * a.itemsize for a in arrays if a is not None))

    def content_sha256(self, rows: int = 4096) -> str:
        """SHA-256 (hex) of what the archive holds: its layout, grid and env, and every per-elite array and label.

        Unlike the file's own checksum it leaves out ``metadata`` (the generator's wall-clock history, the
        platform), so a bit-exact regeneration of an archive gives the same value. Parameters are hashed as loaded
        (float32), so float16 and float32 files of the same values agree too.
        """
        import hashlib
        import json

        h = hashlib.sha256()
        layout = {"spec": self.spec.to_dict(), "grid": self.grid.to_dict(), "env": self.env.to_dict() if self.env else None,
                  "labels": self.labels}
        h.update(json.dumps(layout, sort_keys=True).encode())
        arrays = {"params": self.params, "measures": self.measures, "objectives": self.objectives,
                  "obs_mean": self.obs_mean, "obs_var": self.obs_var, "traj_lengths": self.traj_lengths,
                  **{f"extras/{k}": v for k, v in self.extras.items()}}
        for name in sorted(arrays):
            a = arrays[name]
            if a is None:
                continue
            a = np.asarray(a)
            h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
            for start in range(0, max(len(a), 1), rows):  # in row blocks: params may be a memory map
                h.update(np.ascontiguousarray(a[start:start + rows]).tobytes())
        return h.hexdigest()

    def cell_indices(self) -> np.ndarray:
        """``(N,)`` grid cell of each elite."""
        return self.grid.cell_index(self.measures)

    @property
    def coverage(self) -> float:
        """Fraction of grid cells holding at least one elite."""
        return float(len(np.unique(self.cell_indices())) / self.grid.num_cells)

    def qd_score(
        self, convention: Literal["ppga", "pyribs"] = "ppga", offset: float | None = None
    ) -> float:
        """QD score of the archive (:func:`qd_score` of its elites).

        Args:
            convention: ``"ppga"``: ``sum(objective + offset * traj_length)`` with a per-step ``offset``
                (default: the env's entry in :data:`QD_OFFSETS_PER_STEP`; needs ``traj_lengths``).
                ``"pyribs"``: ``sum(objective - offset)`` with pyribs' ``qd_score_offset`` (default 0).
            offset: Overrides the default offset for the convention.
        """
        if convention == "pyribs":
            return qd_score(self.objectives, convention="pyribs", pyribs_offset=offset or 0.0)
        if offset is None and convention == "ppga":
            if self.env is None or self.env.name not in QD_OFFSETS_PER_STEP:
                raise ValueError("PPGA QD score needs a per-step offset: pass offset= or record the env name")
            offset = QD_OFFSETS_PER_STEP[self.env.name]
        if self.traj_lengths is None and offset:
            raise ValueError(f"{self.source or 'archive'}: PPGA QD score needs trajectory lengths")
        return qd_score(self.objectives, self.traj_lengths, offset, convention=convention)

    # ------------------------------------------------------------ selection
    def select(self, indices: Sequence[int] | np.ndarray) -> Archive:
        """A new archive holding the elites at ``indices`` (copied into memory)."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.ndim != 1:
            raise IndexError("select() takes a 1-D sequence of indices")
        # Sorted reads are much faster on a memory map; restore the requested order afterwards.
        order = np.argsort(idx, kind="stable")
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(order))

        def take(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else np.asarray(a[idx[order]])[inverse]

        return dataclasses.replace(
            self,
            params=np.ascontiguousarray(take(self.params), dtype=np.float32),
            measures=take(self.measures),
            objectives=take(self.objectives),
            obs_mean=take(self.obs_mean),
            obs_var=take(self.obs_var),
            traj_lengths=take(self.traj_lengths),
            labels=None if self.labels is None else [self.labels[i] for i in idx],
            extras={k: take(v) for k, v in self.extras.items()},
            metadata=dict(self.metadata),
        )

    # ------------------------------------------------------------ checking
    def validate(self, nonfinite: Literal["raise", "drop"] = "raise", bounds_tol: float = 1e-6) -> Archive:
        """Check values; return the archive (or a copy without bad elites when ``nonfinite="drop"``).

        Raises:
            ArchiveError: an empty archive, NaN/Inf values (unless dropped), measures outside the grid bounds,
                non-positive observation variances.
        """
        where = self.source or "archive"
        if len(self) == 0:
            raise ArchiveError(f"{where}: the archive is empty (no elites)")
        bad = ~np.isfinite(self.measures).all(1) | ~np.isfinite(self.objectives)
        bad |= ~np.isfinite(self.obs_mean).all(1) | ~np.isfinite(self.obs_var).all(1)
        bad |= ~_rows_finite(self.params)
        if bad.any():
            rows = np.flatnonzero(bad)
            if nonfinite == "raise":
                raise ArchiveError(
                    f"{where}: {len(rows)} elite(s) have NaN or Inf values (first at row {rows[0]}); "
                    "pass nonfinite='drop' (CLI: --drop-nonfinite) to drop them"
                )
            warnings.warn(f"{where}: dropping {len(rows)} elite(s) with NaN or Inf values", stacklevel=2)
            kept = self.select(np.flatnonzero(~bad))
            return kept.validate("raise", bounds_tol)
        lo, up = np.asarray(self.grid.lower), np.asarray(self.grid.upper)
        outside = ((self.measures < lo - bounds_tol) | (self.measures > up + bounds_tol)).any(1)
        if outside.any():
            r = int(np.flatnonzero(outside)[0])
            raise ArchiveError(
                f"{where}: {int(outside.sum())} elite(s) have measures outside the grid bounds "
                f"{self.grid.lower}..{self.grid.upper} (row {r}: {np.asarray(self.measures[r]).tolist()})"
            )
        var = np.asarray(self.obs_var)
        if (var <= 0).any():
            rows, dims = np.nonzero(var <= 0)
            raise ArchiveError(
                f"{where}: {len(rows)} obs_var value(s) are zero or negative (first at row {rows[0]}, obs dim "
                f"{dims[0]}: {var[rows[0], dims[0]]:g}); an observation normaliser's variances must be positive "
                "(fix the normaliser that made the archive)"
            )
        return self

    @property
    def alive_at_end(self) -> float | None:
        """Share of elites whose every evaluation episode lasted the whole episode length (``None`` when the
        archive records neither the per-elite shortest episode, ``extras["min_length"]``, nor the mean one)."""
        if self.env is None or not len(self):
            return None
        lengths = self.extras.get("min_length")
        if lengths is None:
            lengths = self.traj_lengths
        if lengths is None:
            return None
        return float(np.mean(np.asarray(lengths) >= self.env.episode_length))

    def summary(self) -> dict[str, Any]:
        """The facts ``pdiff archive info`` prints."""
        obj = np.asarray(self.objectives, dtype=np.float64)
        out: dict[str, Any] = {
            "source": self.source,
            "num_elites": len(self),
            "measure_dim": self.measure_dim,
            "grid_dims": list(self.grid.dims),
            "obs_dim": self.spec.obs_dim,
            "action_dim": self.spec.action_dim,
            "hidden_sizes": list(self.spec.hidden_sizes),
            "activation": self.spec.activation,
            "num_params": self.spec.num_params,
            "coverage": self.coverage,
            "objective_min": float(obj.min()) if len(obj) else None,
            "objective_mean": float(obj.mean()) if len(obj) else None,
            "objective_max": float(obj.max()) if len(obj) else None,
            "qd_score_pyribs": self.qd_score("pyribs"),
            "env": self.env.to_dict() if self.env else None,
            "episode_length": self.env.episode_length if self.env else None,
            "alive_at_end": self.alive_at_end,
            "has_labels": self.labels is not None,
            "array_bytes": self.nbytes,
        }
        try:
            out["qd_score_ppga"] = self.qd_score("ppga")
        except ValueError:
            out["qd_score_ppga"] = None
        return out


def _describe_shapes(obs: int, act: int, measures: int) -> str:
    return f"obs {obs}, act {act}, {measures} measure{'s' if measures != 1 else ''}"


def check_env_shapes(archive: Archive) -> None:
    """Refuse an archive whose policies do not have the sizes of the env it records.

    The sizes come from :data:`ENV_SHAPES` (:data:`BRAX_V1_ENV_SHAPES` for a ``brax-v1`` archive); an archive that
    records no env, or an env (or Brax v1 env) not listed there, is not checked.

    Raises:
        ArchiveError: naming the file, the recorded env, the policies' sizes and the env's, and the envs the
            policies do fit.
    """
    if archive.env is None:
        return
    v1 = archive.env.backend == "brax-v1"
    table = BRAX_V1_ENV_SHAPES if v1 else ENV_SHAPES
    expected = table.get(archive.env.name)
    found = (archive.spec.obs_dim, archive.spec.action_dim, archive.measure_dim)
    if expected is None or found == expected:
        return
    fits = sorted(name for name, shapes in table.items() if shapes == found)
    what = f"{archive.env.name}{' (Brax v1)' if v1 else ''}"
    raise ArchiveError(
        f"{archive.source or 'archive'}: records env {what}, but its policies have {_describe_shapes(*found)}, "
        f"and {what} has {_describe_shapes(*expected)} ("
        + (f"those are the sizes of {' and '.join(fits)}: " if fits else "")
        + "the file records the wrong env, or its policies were made for another one)"
    )


def _rows_finite(a: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Row-wise ``isfinite(...).all()`` read in chunks so a memory-mapped array is never loaded whole."""
    out = np.empty(len(a), dtype=bool)
    rows = max(1, min(chunk, (16 << 20) // max(a.shape[1] * a.itemsize, 1)))  # 16 MB temporaries at most
    for s in range(0, len(a), rows):
        out[s : s + rows] = np.isfinite(a[s : s + rows]).all(1)
    return out
