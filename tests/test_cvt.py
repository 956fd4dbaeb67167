"""CVT subsets: best elite per region, deterministic for a seed."""

import numpy as np

from lightning_pdiff.archive import cvt_centroids, cvt_subset
from lightning_pdiff.testing.fixtures import make_archive


def test_cvt_subset_is_deterministic_and_seed_dependent():
    a = make_archive(90, grid_dims=(10, 10), seed=1)
    first = cvt_subset(a, n_regions=20, seed=0)
    np.testing.assert_array_equal(first, cvt_subset(a, n_regions=20, seed=0))
    assert not np.array_equal(cvt_centroids(a.grid, 20, seed=0), cvt_centroids(a.grid, 20, seed=1))


def test_cvt_subset_keeps_the_best_elite_of_each_region():
    a = make_archive(90, grid_dims=(10, 10), seed=2)
    centroids = cvt_centroids(a.grid, 15, seed=0)
    idx = cvt_subset(a, n_regions=15, seed=0)
    region = ((a.measures[:, None, :] - centroids[None]) ** 2).sum(-1).argmin(1)
    assert len(idx) == len(np.unique(region))  # one elite per occupied region
    for i in idx:
        members = np.flatnonzero(region == region[i])
        assert a.objectives[i] == a.objectives[members].max()
