"""Archive reconstruction: insert evaluated generated policies into an empty archive of the original grid.

The paper conditions the generator on every cell's measures, rolls the policies out, inserts them into an
empty archive of the same grid (best per cell) and reports QD score, coverage, MEM and the CDF of objectives.
Ratios are only meaningful against the originals re-evaluated the same way (same episodes, same call): build
both results with :func:`reconstruct_archive` and compare them with :func:`compare_reconstructions`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from ribs.archives import GridArchive

from lightning_pdiff.archive.archive import QD_OFFSETS_PER_STEP, GridSpec
from lightning_pdiff.evaluation.metrics import (
    ArrayLike,
    ObjectiveCDF,
    _as_measures,
    _to_numpy,
    mean_error_in_measure,
    objective_cdf,
    qd_score,
)


def empty_grid_archive(grid: GridSpec, pyribs_offset: float = 0.0) -> GridArchive:
    """An empty pyribs ``GridArchive`` over ``grid`` whose solution is the row index of the policy (int64).

    Storing the index rather than the parameters keeps the archive small and lets callers map every cell back
    to the policy (and its trajectory length, target, ...) that fills it.
    """
    return GridArchive(
        solution_dim=(),
        solution_dtype=np.int64,
        dims=grid.dims,
        ranges=grid.ranges,
        qd_score_offset=pyribs_offset,
    )


def insert_best_per_cell(
    objectives: ArrayLike, measures: ArrayLike, grid: GridSpec, pyribs_offset: float = 0.0
) -> tuple[GridArchive, np.ndarray]:
    """Insert policies into an empty archive of ``grid``, keeping the best objective in each cell.

    Args:
        objectives: ``(N,)`` returns.
        measures: ``(N, k)`` measures; values outside the bounds go to edge cells (pyribs clips them).
        grid: The original archive's grid.
        pyribs_offset: pyribs ``qd_score_offset`` stored in the archive.

    Returns:
        ``(archive, inserted)``: the archive, whose solutions are row indices into the inputs, and the ``(N,)``
        mask of rows that were offered to it (rows with a non-finite objective or measure are skipped).
    """
    obj = _to_numpy(objectives).ravel()
    meas = _as_measures(measures, "measures")
    if len(obj) != len(meas):
        raise ValueError(f"{len(obj)} objectives for {len(meas)} measure rows")
    if meas.shape[1] != grid.measure_dim:
        raise ValueError(f"measures have {meas.shape[1]} dims, grid has {grid.measure_dim}")
    ok = np.isfinite(obj) & np.isfinite(meas).all(axis=1)
    archive = empty_grid_archive(grid, pyribs_offset)
    rows = np.flatnonzero(ok)
    if len(rows):
        # One batch add: pyribs keeps the best of several candidates for the same cell (first one on ties).
        archive.add(solution=rows.astype(np.int64), objective=obj[rows], measures=meas[rows])
    return archive, ok


@dataclasses.dataclass
class ReconstructionResult:
    """An archive rebuilt from evaluated policies and its metrics.

    Attributes:
        archive: pyribs archive of the elites; ``archive.data("solution")`` is each elite's row index.
        grid: The grid it was built on.
        elite_rows: ``(E,)`` input row of the policy holding each filled cell, in archive order.
        num_policies: Policies given.
        num_skipped: Policies skipped for a non-finite objective or measure.
        num_cells_filled: ``E``.
        coverage: ``E / grid.num_cells``.
        qd_score_pyribs: ``sum(objective - pyribs_offset)`` over the elites.
        qd_score_ppga: ``sum(objective + offset_per_step * traj_length)`` over the elites; ``None`` unless the
            trajectory lengths and an offset (given or from the env name) are known.
        mem: Mean L2 error between target and achieved measures over all finite policies (not only elites);
            ``None`` without targets.
        cdf: % of grid cells with an elite objective above each threshold.
    """

    archive: GridArchive
    grid: GridSpec
    elite_rows: np.ndarray
    num_policies: int
    num_skipped: int
    num_cells_filled: int
    coverage: float
    qd_score_pyribs: float
    qd_score_ppga: float | None
    mem: float | None
    cdf: ObjectiveCDF


def reconstruct_archive(
    objectives: ArrayLike,
    measures: ArrayLike,
    grid: GridSpec,
    *,
    target_measures: ArrayLike | None = None,
    traj_lengths: ArrayLike | None = None,
    env_name: str | None = None,
    offset_per_step: float | None = None,
    pyribs_offset: float = 0.0,
    cdf_thresholds: ArrayLike | None = None,
) -> ReconstructionResult:
    """Rebuild an archive from evaluated policies and compute the paper's reconstruction metrics.

    Args:
        objectives: ``(N,)`` returns of the evaluated policies (NaN for a rollout that blew up).
        measures: ``(N, k)`` measures they achieved.
        grid: The original archive's grid (an empty archive of it is filled).
        target_measures: ``(N, k)`` measures each policy was conditioned on, for MEM.
        traj_lengths: ``(N,)`` episode lengths, for the PPGA QD score.
        env_name: Env whose :data:`QD_OFFSETS_PER_STEP` entry is the PPGA offset.
        offset_per_step: PPGA per-step offset; overrides ``env_name``.
        pyribs_offset: pyribs ``qd_score_offset``.
        cdf_thresholds: Thresholds of the CDF (default: spread over this archive's objectives; pass shared
            ones to compare archives point by point).

    Raises:
        ValueError: shapes disagree, or ``env_name`` has no known offset.
    """
    obj = _to_numpy(objectives).ravel()
    archive, ok = insert_best_per_cell(obj, measures, grid, pyribs_offset)
    elites = archive.data()
    elite_rows = np.asarray(elites["solution"], dtype=np.int64)
    elite_obj = obj[elite_rows]

    if offset_per_step is None and env_name is not None:
        if env_name not in QD_OFFSETS_PER_STEP:
            raise ValueError(f"no QD-score offset known for env {env_name!r}; pass offset_per_step")
        offset_per_step = QD_OFFSETS_PER_STEP[env_name]
    ppga = None
    if traj_lengths is not None and offset_per_step is not None:
        lengths = _to_numpy(traj_lengths).ravel()
        if len(lengths) != len(obj):
            raise ValueError(f"{len(lengths)} trajectory lengths for {len(obj)} policies")
        ppga = qd_score(elite_obj, lengths[elite_rows], offset_per_step, convention="ppga")

    mem = None
    if target_measures is not None:
        mem = mean_error_in_measure(target_measures, _as_measures(measures, "measures"))

    return ReconstructionResult(
        archive=archive,
        grid=grid,
        elite_rows=elite_rows,
        num_policies=len(obj),
        num_skipped=int((~ok).sum()),
        num_cells_filled=len(elite_rows),
        coverage=len(elite_rows) / grid.num_cells,
        qd_score_pyribs=qd_score(elite_obj, convention="pyribs", pyribs_offset=pyribs_offset),
        qd_score_ppga=ppga,
        mem=mem,
        cdf=objective_cdf(elite_obj, grid.num_cells, cdf_thresholds),
    )


@dataclasses.dataclass(frozen=True)
class ReconstructionComparison:
    """Generated reconstruction relative to the originals re-evaluated the same way (generated / original).

    Attributes:
        qd_ratio_pyribs: Ratio of pyribs-convention QD scores; NaN when the original's is not positive.
        qd_ratio_ppga: Ratio of PPGA-convention QD scores (the paper's table); ``None`` unless both are known.
        coverage_ratio: Ratio of coverages.
    """

    qd_ratio_pyribs: float
    qd_ratio_ppga: float | None
    coverage_ratio: float


def _ratio(num: float, den: float) -> float:
    return num / den if den > 0 else float("nan")


def compare_reconstructions(
    generated: ReconstructionResult, original: ReconstructionResult
) -> ReconstructionComparison:
    """Ratios of QD score and coverage between a generated reconstruction and the re-evaluated originals.

    Raises:
        ValueError: the two were built on different grids, or the original archive is empty.
    """
    if generated.grid != original.grid:
        raise ValueError(f"reconstructions on different grids: {generated.grid} vs {original.grid}")
    if original.num_cells_filled == 0:
        raise ValueError("the original reconstruction is empty: no ratio can be formed")
    ppga = None
    if generated.qd_score_ppga is not None and original.qd_score_ppga is not None:
        ppga = _ratio(generated.qd_score_ppga, original.qd_score_ppga)
    return ReconstructionComparison(
        qd_ratio_pyribs=_ratio(generated.qd_score_pyribs, original.qd_score_pyribs),
        qd_ratio_ppga=ppga,
        coverage_ratio=generated.coverage / original.coverage,
    )
