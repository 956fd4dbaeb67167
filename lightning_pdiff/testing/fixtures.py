"""Seeded fixture archives whose policies are real PPGA-style actor modules.

``python -m lightning_pdiff.testing.fixtures --out DIR`` writes the fixtures the tests and the docs use:
a PPGA-layout pickled DataFrame, a pyribs 0.12 ``GridArchive`` pickle and its DataFrame as CSV. Everything is a
function of the seed, so the files can be rebuilt byte for byte.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lightning_pdiff.archive.archive import ENV_SHAPES, Archive, EnvInfo, GridSpec
from lightning_pdiff.archive.spec import PolicySpec


def _init_actor(spec: PolicySpec, gen: torch.Generator) -> torch.nn.Module:
    """PPGA's init: orthogonal weights (gain sqrt(2), last layer 0.01), zero biases, zero log-std."""
    actor = spec.build_actor()
    linears = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for i, lin in enumerate(linears):
            gain = 0.01 if i == len(linears) - 1 else math.sqrt(2)
            torch.nn.init.orthogonal_(lin.weight, gain=gain, generator=gen)
            lin.bias.zero_()
    return actor


def make_archive(
    n: int = 64,
    spec: PolicySpec | None = None,
    grid_dims: Sequence[int] = (10, 10),
    seed: int = 0,
    env: str | None = "walker2d",
    backend: str = "spring",
    episode_length: int = 1000,
    perturb: float = 0.05,
    labels: bool = False,
) -> Archive:
    """A tiny archive of ``n`` distinct-cell elites.

    Policies come from a few PPGA-initialised parent actors perturbed with Gaussian noise (so the archive has
    the low-dimensional structure of real ones), measures are spread over distinct cells, objectives and
    normalisers are random but plausible.

    ``env`` is the env the archive records (``None``: none). The default, walker2d, is recorded only when the
    policies and the grid have walker2d's sizes: an archive's env must fit its policies (it is checked on read), and
    a tiny test policy fits no env.
    """
    spec = spec or PolicySpec(obs_dim=17, action_dim=6)
    if env == "walker2d" and (spec.obs_dim, spec.action_dim, len(grid_dims)) != ENV_SHAPES["walker2d"]:
        env = None
    grid = GridSpec.unit(grid_dims)
    if n > grid.num_cells:
        raise ValueError(f"{n} elites do not fit {grid.num_cells} cells")
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    parents = [torch.cat([p.detach().flatten() for p in _init_actor(spec, gen).parameters()]) for _ in range(4)]
    params = np.empty((n, spec.num_params), np.float32)
    for i in range(n):
        base = parents[i % len(parents)]
        params[i] = (base + perturb * torch.randn(base.shape, generator=gen) * (base.abs().mean() + 1e-3)).numpy()
    if spec.has_logstd:
        params[:, : spec.action_dim] = rng.uniform(-1.5, -0.5, (n, spec.action_dim))

    cells = rng.choice(grid.num_cells, size=n, replace=False)
    coords = np.stack(np.unravel_index(cells, grid.dims), 1).astype(np.float64)
    measures = ((coords + rng.uniform(0.1, 0.9, coords.shape)) / np.asarray(grid.dims)).astype(np.float32)
    traj = rng.integers(episode_length // 4, episode_length + 1, n).astype(np.int32)
    objectives = (rng.normal(300.0, 80.0, n) * traj / episode_length).astype(np.float32)
    obs_mean = rng.normal(0.0, 0.5, (n, spec.obs_dim)).astype(np.float32)
    obs_var = rng.uniform(0.2, 3.0, (n, spec.obs_dim)).astype(np.float32)
    text = None
    if labels:
        words = ["walk", "hop", "run", "shuffle"]
        text = [f"{words[int(c) % 4]} with feet {m[0]:.1f} {m[-1]:.1f}" for c, m in zip(cells, measures)]
    return Archive(
        params=params,
        measures=measures,
        objectives=objectives,
        obs_mean=obs_mean,
        obs_var=obs_var,
        spec=spec,
        grid=grid,
        env=None if env is None else EnvInfo(env, backend, episode_length),
        traj_lengths=traj,
        labels=text,
        metadata={"fixture_seed": seed},
        source="fixture",
    )


def ppga_dataframe(archive: Archive, normalizer_as: str = "state_dict") -> Any:
    """The archive as PPGA pickles it: pyribs 0.4 ``as_pandas(include_solutions=True, include_metadata=True)``.

    Columns ``index, measure_0.., objective, solution_0.., metadata``; metadata is
    ``{"traj_length": int, "obs_normalizer": <NormalizeObservation state dict, or the module itself>}``.
    """
    import pandas as pd

    from lightning_pdiff.testing.ppga_modules import NormalizeObservation

    n, k = archive.measures.shape
    cols: dict[str, Any] = {"index": archive.cell_indices()}
    for i in range(k):
        cols[f"measure_{i}"] = archive.measures[:, i]
    cols["objective"] = archive.objectives
    sol = pd.DataFrame(np.asarray(archive.params), columns=[f"solution_{i}" for i in range(archive.spec.num_params)])
    meta = []
    for i in range(n):
        norm = NormalizeObservation(archive.spec.obs_dim)
        norm.obs_rms.mean[:] = torch.from_numpy(archive.obs_mean[i])
        norm.obs_rms.var[:] = torch.from_numpy(archive.obs_var[i])
        entry = norm.state_dict() if normalizer_as == "state_dict" else norm
        traj = int(archive.traj_lengths[i]) if archive.traj_lengths is not None else 1000
        meta.append({"traj_length": traj, "obs_normalizer": entry})
    df = pd.concat([pd.DataFrame(cols), sol], axis=1)
    df["metadata"] = meta
    return df


def pyribs_grid_archive(archive: Archive) -> Any:
    """The archive as a pyribs >= 0.7 ``GridArchive`` with obs-normaliser and trajectory-length extra fields."""
    from ribs.archives import GridArchive

    obs = archive.spec.obs_dim
    ga = GridArchive(
        solution_dim=archive.spec.num_params,
        dims=archive.grid.dims,
        ranges=archive.grid.ranges,
        extra_fields={
            "obs_mean": ((obs,), np.float32),
            "obs_var": ((obs,), np.float32),
            "traj_length": ((), np.int32),
        },
    )
    ga.add(
        np.asarray(archive.params),
        archive.objectives,
        archive.measures,
        obs_mean=archive.obs_mean,
        obs_var=archive.obs_var,
        traj_length=archive.traj_lengths,
    )
    return ga


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--num-elites", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    import pickle

    from lightning_pdiff.archive.files import atomic_writer

    archive = make_archive(args.num_elites, seed=args.seed)
    ga = pyribs_grid_archive(archive)
    # Each file whole or not at all (a pandas or pickle writer given a handle writes into it as to a path).
    with atomic_writer(args.out / "ppga_walker2d.pkl") as f:
        ppga_dataframe(archive).to_pickle(f)
    with atomic_writer(args.out / "pyribs_walker2d.pkl") as f:
        pickle.dump(ga, f)
    with atomic_writer(args.out / "pyribs_walker2d.csv", "w") as f:
        ga.data(return_type="pandas").to_csv(f, index=False)


if __name__ == "__main__":
    main()
