"""Shared fixtures: small seeded archives written in every supported format."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

from lightning_pdiff.archive import PolicySpec, save_archive
from lightning_pdiff.testing.fixtures import make_archive, ppga_dataframe, pyribs_grid_archive


@pytest.fixture(scope="session")
def small_archive():
    """40 walker2d-shaped elites on a 10x10 grid, with labels."""
    return make_archive(40, grid_dims=(10, 10), seed=0, labels=True)


@pytest.fixture(scope="session")
def tiny_spec() -> PolicySpec:
    return PolicySpec(obs_dim=5, action_dim=2, hidden_sizes=(16, 16))


@pytest.fixture(scope="session")
def archive_files(tmp_path_factory, small_archive) -> dict[str, Path]:
    """The small archive as native, PPGA pickle, pyribs pickle and pyribs CSV files."""
    d = tmp_path_factory.mktemp("archives")
    files = {
        "native": save_archive(small_archive, d / "native.safetensors"),
        "ppga": d / "ppga.pkl",
        "pyribs": d / "pyribs.pkl",
        "csv": d / "pyribs.csv",
    }
    ppga_dataframe(small_archive).to_pickle(files["ppga"])
    ga = pyribs_grid_archive(small_archive)
    with open(files["pyribs"], "wb") as f:
        pickle.dump(ga, f)
    ga.data(return_type="pandas").to_csv(files["csv"], index=False)
    return files


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Tiny test models run several times faster on one intra-op thread on a 2-core machine."""
    import torch

    torch.set_num_threads(1)
