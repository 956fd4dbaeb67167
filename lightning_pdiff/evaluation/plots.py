"""Figures for evaluation: archive heatmaps, objective CDFs and target-vs-achieved measure plots.

Every helper builds a standalone :class:`matplotlib.figure.Figure` (no pyplot figure manager, so it is safe in
training callbacks, threads and headless runs) and returns it; :func:`save_figure` writes one to disk, atomically.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from ribs.archives import GridArchive
from ribs.visualize import grid_archive_heatmap

from lightning_pdiff.archive.archive import GridSpec
from lightning_pdiff.archive.files import atomic_writer
from lightning_pdiff.evaluation.metrics import ArrayLike, ObjectiveCDF, _as_measures
from lightning_pdiff.evaluation.reconstruction import ReconstructionResult, insert_best_per_cell

#: What a heatmap can be drawn from: a pyribs archive, a reconstruction, or ``(measures, objectives, grid)``.
HeatmapSource = GridArchive | ReconstructionResult | tuple[ArrayLike, ArrayLike, GridSpec]


def _to_archive(source: HeatmapSource) -> GridArchive:
    if isinstance(source, GridArchive):
        return source
    if isinstance(source, ReconstructionResult):
        return source.archive
    measures, objectives, grid = source
    return insert_best_per_cell(objectives, measures, grid)[0]


def _plotted_archive(source: HeatmapSource, dims: Sequence[int] | None) -> GridArchive:
    """The 1-D or 2-D archive to draw: the source itself, or its max-projection onto measure ``dims``.

    Raises:
        ValueError: the archive has more than two measures and ``dims`` does not pick one or two of them.
    """
    archive = _to_archive(source)
    k = archive.measure_dim
    if dims is None:
        if k > 2:
            raise ValueError(
                f"a heatmap shows 1 or 2 measures but the archive has {k}; pass dims=(i, j) to plot the best "
                "objective over the other measures"
            )
        return archive
    dims = tuple(int(d) for d in dims)
    if not 1 <= len(dims) <= 2 or len(set(dims)) != len(dims) or not all(0 <= d < k for d in dims):
        raise ValueError(f"dims must name one or two distinct measures out of {k}, got {dims}")
    if dims == tuple(range(k)):
        return archive
    grid = GridSpec(
        tuple(int(archive.dims[d]) for d in dims),
        tuple(float(archive.lower_bounds[d]) for d in dims),
        tuple(float(archive.upper_bounds[d]) for d in dims),
    )
    elites = archive.data()
    # Re-inserting every elite into the smaller grid keeps the best over the collapsed measures per cell.
    return insert_best_per_cell(elites["objective"], elites["measures"][:, list(dims)], grid)[0]


def _objective_range(archives: Sequence[GridArchive]) -> tuple[float | None, float | None]:
    values = np.concatenate([np.asarray(a.data("objective"), dtype=np.float64) for a in archives])
    if len(values) == 0:
        return None, None
    return float(values.min()), float(values.max())


def _draw_heatmap(
    ax: Axes,
    archive: GridArchive,
    vmin: float | None,
    vmax: float | None,
    cmap: str,
    measure_names: Sequence[str] | None,
    title: str | None,
    colorbar: bool,
) -> None:
    grid_archive_heatmap(archive, ax=ax, vmin=vmin, vmax=vmax, cmap=cmap, cbar="auto" if colorbar else None)
    names = list(measure_names) if measure_names is not None else [f"measure {i}" for i in range(archive.measure_dim)]
    ax.set_xlabel(names[0])
    if archive.measure_dim == 2:
        ax.set_ylabel(names[1])
    if title:
        ax.set_title(title)


def heatmap_figure(
    source: HeatmapSource,
    *,
    dims: Sequence[int] | None = None,
    title: str | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = "magma",
    measure_names: Sequence[str] | None = None,
    figsize: tuple[float, float] = (6.0, 5.0),
) -> Figure:
    """Heatmap of the best objective per cell of a 1-D or 2-D grid archive.

    Args:
        source: A pyribs ``GridArchive``, a :class:`ReconstructionResult`, or ``(measures (N, k), objectives
            (N,), grid)`` (inserted best-per-cell first).
        dims: Measures to show. Needed for archives with more than two measures (e.g. ant's 4-D grid): each
            shown cell then holds the best objective over all cells that project onto it.
        title: Axes title.
        vmin: Lower end of the colour scale (default: the lowest objective shown).
        vmax: Upper end of the colour scale (default: the highest objective shown).
        cmap: Matplotlib colormap name.
        measure_names: Axis labels for the shown measures.
        figsize: Figure size in inches.

    Raises:
        ValueError: more than two measures and no ``dims``.
    """
    archive = _plotted_archive(source, dims)
    fig = Figure(figsize=figsize, layout="constrained")
    ax = fig.add_subplot()
    _draw_heatmap(ax, archive, vmin, vmax, cmap, measure_names, title, colorbar=True)
    return fig


def side_by_side_heatmaps(
    original: HeatmapSource,
    generated: HeatmapSource,
    *,
    dims: Sequence[int] | None = None,
    titles: tuple[str, str] = ("Original", "Generated"),
    cmap: str = "magma",
    measure_names: Sequence[str] | None = None,
    figsize: tuple[float, float] = (11.0, 4.5),
) -> Figure:
    """Two heatmaps (original, generated) on one shared colour scale with one colour bar.

    Args: as :func:`heatmap_figure`; ``titles`` label the two panels.
    """
    archives = [_plotted_archive(original, dims), _plotted_archive(generated, dims)]
    vmin, vmax = _objective_range(archives)
    fig = Figure(figsize=figsize, layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, archive, title in zip(axes, archives, titles, strict=True):
        _draw_heatmap(ax, archive, vmin, vmax, cmap, measure_names, title, colorbar=False)
    # Both panels use the same norm, so either mesh can drive the shared colour bar.
    fig.colorbar(axes[1].collections[-1], ax=list(axes), label="objective")
    return fig


def cdf_figure(
    cdfs: Mapping[str, ObjectiveCDF], *, title: str | None = None, figsize: tuple[float, float] = (6.0, 4.5)
) -> Figure:
    """The paper's archive CDF: % of grid cells with objective above ``x``, one line per named archive."""
    fig = Figure(figsize=figsize, layout="constrained")
    ax = fig.add_subplot()
    for name, cdf in cdfs.items():
        ax.plot(cdf.thresholds, cdf.percent_cells, label=name)
    ax.set_xlabel("objective x")
    ax.set_ylabel("% of cells with objective > x")
    ax.set_ylim(bottom=0.0)
    if cdfs:
        ax.legend()
    if title:
        ax.set_title(title)
    return fig


def measure_scatter_figure(
    original_measures: ArrayLike,
    generated_measures: ArrayLike,
    *,
    title: str | None = None,
    measure_names: Sequence[str] | None = None,
    figsize: tuple[float, float] = (6.0, 5.0),
) -> Figure:
    """Original (or target) measures against the generated policies' measures, a line joining each pair.

    Only the first two measure dimensions are drawn; with one measure the y axis is the pair's row index.

    Args:
        original_measures: ``(N, k)`` measures of the originals, or the conditioning targets.
        generated_measures: ``(N, k)`` measures the generated policies achieved (non-finite pairs are skipped).
    """
    orig = _as_measures(original_measures, "original measures")
    gen = _as_measures(generated_measures, "generated measures")
    if orig.shape != gen.shape:
        raise ValueError(f"original measures {orig.shape} and generated measures {gen.shape} differ in shape")
    one_dim = orig.shape[1] == 1
    if one_dim:
        rows = np.arange(len(orig), dtype=np.float64)[:, None]
        orig, gen = np.hstack([orig, rows]), np.hstack([gen, rows])
    orig, gen = orig[:, :2], gen[:, :2]
    keep = np.isfinite(orig).all(1) & np.isfinite(gen).all(1)
    orig, gen = orig[keep], gen[keep]

    fig = Figure(figsize=figsize, layout="constrained")
    ax = fig.add_subplot()
    ax.add_collection(LineCollection(np.stack([orig, gen], axis=1), colors="0.6", linewidths=0.8, zorder=1))
    ax.scatter(orig[:, 0], orig[:, 1], s=14, label="original", zorder=2)
    ax.scatter(gen[:, 0], gen[:, 1], s=14, marker="x", label="generated", zorder=3)
    names = list(measure_names) if measure_names is not None else ["measure 0", "measure 1"]
    ax.set_xlabel(names[0])
    ax.set_ylabel("pair" if one_dim else names[1])
    ax.legend()
    if title:
        ax.set_title(title)
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 150) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix, PNG without one), creating parent folders; returns the path.

    The figure is drawn onto a temporary file next to ``path`` that replaces it only once complete
    (:func:`~lightning_pdiff.archive.files.atomic_writer`): a full disk or a failing backend leaves the earlier
    file as it was.

    Raises:
        WriteError: the file could not be written (nothing was replaced).
    """
    out = Path(path)
    fmt = out.suffix[1:].lower() or "png"
    with atomic_writer(out) as f:
        fig.savefig(f, dpi=dpi, format=fmt)
    return out
