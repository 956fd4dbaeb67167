"""CVT subsets of an archive: the best elite in each region of a centroidal Voronoi tessellation of measure space.

The paper evaluates generated policies on a small, evenly spread subset of the archive: measure space is cut into
``n_regions`` CVT regions (pyribs' k-means centroids), and the highest-objective elite of each region is kept.
Centroids are recomputed from their inputs (bounds, count, seed) each time; they are cheap at these sizes and so
nothing can be reused from a cache made for another configuration.
"""

from __future__ import annotations

import numpy as np

from lightning_pdiff.archive.archive import Archive, GridSpec


def cvt_centroids(grid: GridSpec, n_regions: int = 50, seed: int = 0, samples: int = 20_000) -> np.ndarray:
    """``(n_regions, k)`` CVT centroids over the grid's measure bounds, deterministic for ``seed``."""
    from ribs.archives import k_means_centroids

    centroids, _ = k_means_centroids(
        centroids=n_regions, ranges=grid.ranges, samples=samples, dtype=np.float64, seed=seed
    )
    return np.asarray(centroids)


def cvt_subset(archive: Archive, n_regions: int = 50, seed: int = 0, samples: int = 20_000) -> np.ndarray:
    """Indices of the best elite in each CVT region that holds at least one elite.

    Args:
        archive: Any archive.
        n_regions: Number of CVT regions.
        seed: Seed of the k-means sampling; the same seed gives the same subset.
        samples: Uniform samples k-means is run on.

    Returns:
        ``(m,)`` int64 indices into ``archive``, ``m <= n_regions``, ordered by region.
    """
    centroids = cvt_centroids(archive.grid, n_regions, seed, samples)
    measures = np.asarray(archive.measures, dtype=np.float64)
    d2 = ((measures[:, None, :] - centroids[None, :, :]) ** 2).sum(-1)
    region = d2.argmin(1)
    obj = np.asarray(archive.objectives, dtype=np.float64)
    out = []
    for r in range(n_regions):
        members = np.flatnonzero(region == r)
        if len(members):
            # argmax takes the first maximum, so ties break by elite order: still deterministic.
            out.append(members[np.argmax(obj[members])])
    return np.asarray(out, dtype=np.int64)
