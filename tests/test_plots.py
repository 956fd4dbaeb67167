"""Figures build without pyplot, save to PNG, share colour scales, and project 4-D grids by the max."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import LineCollection, QuadMesh
from matplotlib.figure import Figure

from lightning_pdiff.archive.archive import GridSpec
from lightning_pdiff.evaluation.plots import (
    cdf_figure,
    heatmap_figure,
    measure_scatter_figure,
    save_figure,
    side_by_side_heatmaps,
)
from lightning_pdiff.evaluation.reconstruction import insert_best_per_cell, reconstruct_archive

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _saved_png(fig: Figure, path) -> bytes:
    data = save_figure(fig, path).read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 1000
    return data


def _mesh(fig: Figure, ax_index: int = 0) -> QuadMesh:
    meshes = [c for c in fig.axes[ax_index].collections if isinstance(c, QuadMesh)]
    assert len(meshes) == 1
    return meshes[0]


def _random_policies(k: int, n: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    m = rng.uniform(size=(n, k))
    return m, 100.0 * m.sum(1) + rng.normal(0, 5, n)


def test_heatmaps_1d_and_2d_save_to_png(tmp_path):
    m2, obj2 = _random_policies(2)
    fig2 = heatmap_figure((m2, obj2, GridSpec.unit((10, 10))), title="walker2d", measure_names=["left", "right"])
    _saved_png(fig2, tmp_path / "nested" / "heatmap_2d.png")
    assert fig2.axes[0].get_xlabel() == "left" and fig2.axes[0].get_ylabel() == "right"

    m1, obj1 = _random_policies(1)
    archive, _ = insert_best_per_cell(obj1, m1, GridSpec.unit((20,)))
    fig1 = heatmap_figure(archive)
    _saved_png(fig1, tmp_path / "heatmap_1d.png")
    # Colour limits default to the objectives shown.
    assert _mesh(fig1).norm.vmax == pytest.approx(float(np.max(archive.data("objective"))))
    # Nothing was registered with pyplot's global figure manager (safe in callbacks and threads).
    assert plt.get_fignums() == []


def test_side_by_side_shares_one_colour_scale(tmp_path):
    grid = GridSpec.unit((8, 8))
    m, obj = _random_policies(2)
    original = reconstruct_archive(obj, m, grid)
    generated = reconstruct_archive(0.5 * obj[:100], m[:100], grid)
    fig = side_by_side_heatmaps(original, generated)
    _saved_png(fig, tmp_path / "side_by_side.png")
    left, right = _mesh(fig, 0), _mesh(fig, 1)
    both = np.concatenate([original.archive.data("objective"), generated.archive.data("objective")])
    for mesh in (left, right):
        assert (mesh.norm.vmin, mesh.norm.vmax) == pytest.approx((both.min(), both.max()))
    assert len(fig.axes) == 3  # two panels and one shared colour bar


def test_4d_grid_needs_dims_and_projects_by_max():
    grid = GridSpec.unit((2, 2, 2, 2))
    # Three elites project onto cell (0, 0) of measures (0, 1); the projection keeps the best, 7.
    measures = np.array([[0.1, 0.1, 0.1, 0.1], [0.1, 0.1, 0.9, 0.1], [0.1, 0.1, 0.9, 0.9], [0.9, 0.9, 0.1, 0.1]])
    objectives = np.array([3.0, 7.0, 5.0, 2.0])
    with pytest.raises(ValueError, match="dims"):
        heatmap_figure((measures, objectives, grid))
    fig = heatmap_figure((measures, objectives, grid), dims=(0, 1))
    colours = np.ma.filled(_mesh(fig).get_array(), np.nan).reshape(2, 2)  # rows: measure 1, columns: measure 0
    np.testing.assert_array_equal(colours, [[7.0, np.nan], [np.nan, 2.0]])
    with pytest.raises(ValueError, match="distinct"):
        heatmap_figure((measures, objectives, grid), dims=(0, 0))


def test_cdf_figure_draws_one_line_per_archive(tmp_path):
    grid = GridSpec.unit((5, 5))
    m, obj = _random_policies(2)
    results = {"original": reconstruct_archive(obj, m, grid), "generated": reconstruct_archive(obj[:50], m[:50], grid)}
    fig = cdf_figure({name: r.cdf for name, r in results.items()}, title="CDF")
    _saved_png(fig, tmp_path / "cdf.png")
    lines = fig.axes[0].get_lines()
    assert [ln.get_label() for ln in lines] == ["original", "generated"]
    np.testing.assert_array_equal(lines[0].get_ydata(), results["original"].cdf.percent_cells)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_measure_scatter_joins_each_finite_pair(tmp_path, k):
    rng = np.random.default_rng(k)
    target = rng.uniform(size=(12, k))
    achieved = target + rng.normal(0, 0.05, (12, k))
    achieved[3] = np.nan
    fig = measure_scatter_figure(target, achieved)
    _saved_png(fig, tmp_path / f"scatter_{k}d.png")
    (lines,) = [c for c in fig.axes[0].collections if isinstance(c, LineCollection)]
    segments = lines.get_segments()
    assert len(segments) == 11
    np.testing.assert_allclose(segments[0][0, 0], target[0, 0])
    np.testing.assert_allclose(segments[0][1, 0], achieved[0, 0])
