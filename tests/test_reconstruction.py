"""Archive reconstruction: best per cell, NaN policies skipped, metrics by hand, ratios to the originals."""

from __future__ import annotations

import numpy as np
import pytest

from lightning_pdiff.archive.archive import QD_OFFSETS_PER_STEP, GridSpec
from lightning_pdiff.evaluation.metrics import coverage, qd_score
from lightning_pdiff.evaluation.reconstruction import compare_reconstructions, reconstruct_archive

GRID = GridSpec.unit((2, 2))
# Rows 0 and 1 share cell (0, 0) (row 1 is better), row 2 is alone in (1, 1), row 3 blew up (NaN objective)
# in cell (1, 0), row 4 has a NaN measure.
OBJECTIVES = np.array([1.0, 5.0, 3.0, np.nan, 2.0])
MEASURES = np.array([[0.1, 0.1], [0.3, 0.2], [0.9, 0.8], [0.9, 0.1], [np.nan, 0.5]])
TARGETS = np.array([[0.1, 0.1], [0.0, 0.2], [0.9, 0.4], [0.9, 0.1], [0.5, 0.5]])
LENGTHS = np.array([10, 20, 30, 40, 50])


def test_keeps_best_per_cell_and_skips_nans():
    r = reconstruct_archive(
        OBJECTIVES, MEASURES, GRID, target_measures=TARGETS, traj_lengths=LENGTHS, offset_per_step=0.5
    )
    assert sorted(r.elite_rows.tolist()) == [1, 2]
    by_row = dict(zip(r.elite_rows.tolist(), np.asarray(r.archive.data("objective")).tolist(), strict=True))
    assert by_row == {1: 5.0, 2: 3.0}
    assert (r.num_policies, r.num_skipped, r.num_cells_filled) == (5, 2, 2)
    assert r.coverage == pytest.approx(2 / 4)
    assert r.qd_score_pyribs == pytest.approx(5.0 + 3.0)
    assert r.qd_score_ppga == pytest.approx((5.0 + 0.5 * 20) + (3.0 + 0.5 * 30))
    # MEM over every policy with finite measures, elite or not (rows 0-3, NaN objective included): 0, 0.3, 0.4, 0.
    assert r.mem == pytest.approx((0.0 + 0.3 + 0.4 + 0.0) / 4)


def test_offsets_from_env_name_and_missing_inputs():
    r = reconstruct_archive(OBJECTIVES, MEASURES, GRID, traj_lengths=LENGTHS, env_name="walker2d", pyribs_offset=-1.0)
    off = QD_OFFSETS_PER_STEP["walker2d"]
    assert r.qd_score_ppga == pytest.approx(5.0 + 3.0 + off * (20 + 30))
    assert r.qd_score_pyribs == pytest.approx((5.0 + 1.0) + (3.0 + 1.0))
    # pyribs' own bookkeeping agrees.
    assert float(r.archive.stats.qd_score) == pytest.approx(r.qd_score_pyribs)
    bare = reconstruct_archive(OBJECTIVES, MEASURES, GRID, env_name="walker2d")
    assert bare.qd_score_ppga is None and bare.mem is None
    with pytest.raises(ValueError, match="offset"):
        reconstruct_archive(OBJECTIVES, MEASURES, GRID, traj_lengths=LENGTHS, env_name="cartpole")


def test_cdf_counts_cells_of_the_whole_grid():
    r = reconstruct_archive(OBJECTIVES, MEASURES, GRID, cdf_thresholds=[0.0, 3.0, 4.0, 5.0])
    # Elites 5 and 3 out of 4 cells: above 0 -> 2, above 3 -> 1, above 4 -> 1, above 5 -> 0.
    np.testing.assert_allclose(r.cdf.percent_cells, [50.0, 25.0, 25.0, 0.0])


def test_agrees_with_metric_functions_on_random_policies():
    rng = np.random.default_rng(0)
    grid = GridSpec.unit((5, 5))
    obj, meas, lengths = rng.normal(100, 20, 200), rng.uniform(size=(200, 2)), rng.integers(100, 1000, 200)
    r = reconstruct_archive(obj, meas, grid, traj_lengths=lengths, offset_per_step=1.0)
    assert r.coverage == pytest.approx(coverage(meas, grid))
    # Best per cell, computed by hand through the grid's own cell index.
    cells = grid.cell_index(meas)
    best = {c: int(np.flatnonzero(cells == c)[np.argmax(obj[cells == c])]) for c in np.unique(cells)}
    assert sorted(r.elite_rows.tolist()) == sorted(best.values())
    rows = np.array(sorted(best.values()))
    assert r.qd_score_ppga == pytest.approx(qd_score(obj[rows], lengths[rows], 1.0))


def test_compare_reconstructions_ratios_by_hand():
    original = reconstruct_archive(
        np.array([4.0, 4.0, 4.0, 4.0]),
        np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9], [0.9, 0.9]]),
        GRID,
        traj_lengths=np.array([10, 10, 10, 10]),
        offset_per_step=1.0,
    )
    generated = reconstruct_archive(OBJECTIVES, MEASURES, GRID, traj_lengths=LENGTHS, offset_per_step=1.0)
    cmp = compare_reconstructions(generated, original)
    assert cmp.coverage_ratio == pytest.approx(0.5 / 1.0)
    assert cmp.qd_ratio_pyribs == pytest.approx(8.0 / 16.0)
    assert cmp.qd_ratio_ppga == pytest.approx((5 + 20 + 3 + 30) / (4 * 14))
    no_lengths = reconstruct_archive(OBJECTIVES, MEASURES, GRID)
    assert compare_reconstructions(no_lengths, original).qd_ratio_ppga is None
    with pytest.raises(ValueError, match="grids"):
        compare_reconstructions(reconstruct_archive(OBJECTIVES, MEASURES, GridSpec.unit((3, 3))), original)
