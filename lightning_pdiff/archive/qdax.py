"""QDax repertoires: the files ``MapElitesRepertoire.save`` writes (QDax 0.4), and an ``.npz`` of the same fields.

QDax 0.4's ``repertoire.save(path)`` writes four ``.npy`` files named ``path + "<field>.npy"``, one row per cell of
the tessellation:

- ``genotypes.npy`` ``(cells, P)``: each cell's genotype pytree ravelled by ``jax.flatten_util.ravel_pytree``;
- ``fitnesses.npy`` ``(cells,)`` (QDax 0.5 keeps ``(cells, 1)``): ``-inf`` marks an empty cell;
- ``descriptors.npy`` ``(cells, k)`` and ``centroids.npy`` ``(cells, k)``.

QDax 0.5 has no ``save``; an ``.npz`` with the keys ``genotypes``, ``fitnesses``, ``descriptors`` and (optionally)
``centroids`` holds the same fields (``numpy.savez(path, genotypes=..., ...)``, genotypes ravelled as above).

A genotype does not say what network it is, so the reader takes the policy from the caller: QDax's flax ``MLP``
(``qdax.core.neuroevolution.networks.networks.MLP``) with ``layer_sizes = hidden_sizes + (action_dim,)``, its hidden
``activation`` (QDax's default is ReLU) and ``final_activation=None``. Its parameters are
``{"params": {"Dense_0": {"bias": (h0,), "kernel": (obs, h0)}, ...}}``; ``ravel_pytree`` concatenates the leaves in
key order, keys sorted as strings, so ``Dense_10`` comes before ``Dense_2`` and each layer's bias before its
kernel. Kernels are ``(in, out)``: the project's layout (:mod:`lightning_pdiff.archive.spec`) stores the
transpose. QDax's policies have no ``actor_logstd`` and no observation normaliser (the identity is recorded).

A final ``tanh`` (QDax's examples set ``final_activation=jnp.tanh``) is refused: the project's actors end in a
linear layer whose actions the env clips to ``[-1, 1]``, and ``tanh(x)`` is not ``clip(x, -1, 1)``, so no choice of
parameters of the project's actor acts like such a policy.

Files are read with ``allow_pickle=False``: nothing in them runs.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lightning_pdiff.archive.archive import (
    BRAX_V1_ENV_SHAPES,
    DEFAULT_GRID_DIMS,
    ENV_SHAPES,
    Archive,
    ArchiveError,
    EnvInfo,
    GridSpec,
)
from lightning_pdiff.archive.spec import PolicySpec

#: The repertoire's fields, in the order QDax 0.4's ``save`` writes them.
FIELDS = ("genotypes", "fitnesses", "descriptors", "centroids")
#: QDax 0.4's envs are Brax v1's (``brax.v1.envs``); QDax 0.5's ``create`` defaults to the ``spring`` pipeline.
DEFAULT_BACKEND = {"qdax-0.4-npy": "brax-v1", "qdax-npz": "spring"}


def flax_mlp_leaves(spec: PolicySpec) -> list[tuple[str, tuple[int, ...]]]:
    """The leaves of QDax's flax MLP parameters for ``spec``, in ``ravel_pytree`` order: ``(path, shape)``.

    Args:
        spec: The policy (no ``actor_logstd``; its ``layer_sizes`` are the MLP's input and ``layer_sizes``).

    Returns:
        ``[("params/Dense_0/bias", (h0,)), ("params/Dense_0/kernel", (obs, h0)), ("params/Dense_1/bias", ...), ...]``
        with the layers in string order of their names (``Dense_10`` before ``Dense_2``).
    """
    sizes = spec.layer_sizes
    layers = sorted(range(spec.num_layers), key=lambda i: f"Dense_{i}")
    out: list[tuple[str, tuple[int, ...]]] = []
    for i in layers:
        out.append((f"params/Dense_{i}/bias", (sizes[i + 1],)))
        out.append((f"params/Dense_{i}/kernel", (sizes[i], sizes[i + 1])))
    return out


def genotype_permutation(spec: PolicySpec) -> np.ndarray:
    """``perm`` with ``params = genotypes[:, perm]``: QDax's ravelled MLP genotype to the project's flat layout.

    The inverse, project parameters to QDax genotypes, is ``genotypes = params[:, np.argsort(perm)]``.

    Raises:
        ValueError: ``spec`` has an ``actor_logstd`` (QDax's MLP has none).
    """
    if spec.has_logstd:
        raise ValueError(f"{spec.describe()} has an actor_logstd; QDax's MLP has none (use has_logstd=False)")
    where: dict[str, np.ndarray] = {}
    start = 0
    for path, shape in flax_mlp_leaves(spec):
        size = int(np.prod(shape))
        where[path] = np.arange(start, start + size).reshape(shape)
        start += size
    parts = []
    for i in range(spec.num_layers):
        parts.append(where[f"params/Dense_{i}/kernel"].T.ravel())  # the project's weight is [out, in]
        parts.append(where[f"params/Dense_{i}/bias"])
    perm = np.concatenate(parts)
    assert len(perm) == spec.num_params
    return perm


def qdax_files(path: str | os.PathLike) -> dict[str, Path] | None:
    """The QDax files at ``path``, or ``None`` when ``path`` is not a QDax repertoire.

    ``path`` may be an ``.npz``; a folder holding ``genotypes.npy`` (``repertoire.save("folder/")``); the prefix
    given to ``save`` (``runs/me_`` for ``runs/me_genotypes.npy``); or one of the four ``.npy`` files.

    Returns:
        ``{"npz": path}``, or ``{field: path + field + ".npy"}`` for the four fields (which may not all exist).
    """
    p = Path(path)
    if p.suffix == ".npz":
        return {"npz": p} if p.is_file() else None
    if p.is_dir():
        prefix = str(p) + os.sep
        if not any(Path(prefix + f"{f}.npy").exists() for f in FIELDS):
            return None
    elif p.suffix == ".npy" and any(p.name.endswith(f"{f}.npy") for f in FIELDS):
        field = next(f for f in FIELDS if p.name.endswith(f"{f}.npy"))
        prefix = str(p)[: -len(f"{field}.npy")]
    elif not p.exists() and any(Path(str(p) + f"{f}.npy").exists() for f in FIELDS):
        prefix = str(p)
    else:
        return None
    return {f: Path(prefix + f"{f}.npy") for f in FIELDS}


def archive_files(path: str | os.PathLike) -> list[Path]:
    """The files an archive path names: the path itself, or a QDax repertoire's ``.npy`` files in field order."""
    files = qdax_files(path)
    if files is None or "npz" in files:
        return [Path(path)]
    return [f for f in files.values() if f.exists()]


def load_qdax(
    path: str | os.PathLike,
    *,
    env: str | None = None,
    backend: str | None = None,
    episode_length: int | None = None,
    grid_dims: Sequence[int] | None = None,
    hidden_sizes: Sequence[int] | None = None,
    activation: str | None = None,
    final_activation: str | None = None,
) -> Archive:
    """Read a QDax repertoire (see the module docstring) into an :class:`Archive` of its filled cells.

    Args:
        path: An ``.npz``, a folder or ``save`` prefix of the four ``.npy`` files, or one of them.
        env: The env the repertoire was made on (required: its sizes give the MLP's input and output).
        backend: Brax pipeline (default ``brax-v1`` for the ``.npy`` files of QDax 0.4, ``spring`` for an ``.npz``).
        episode_length: Episode length (default 1000, QDax's).
        grid_dims: Cells per measure; default: the centroids' own grid when they form one, else the env's grid.
        hidden_sizes: The MLP's hidden widths (required).
        activation: Its hidden nonlinearity, ``"relu"`` (QDax's default) or ``"tanh"`` (required).
        final_activation: ``"none"`` (required; ``"tanh"`` is refused, see the module docstring).

    Returns:
        The filled cells (fitness not ``-inf``) in cell order, parameters in the project's layout, the identity
        observation normaliser, the repertoire's row of each elite in ``extras["qdax_cell"]``.

    Raises:
        ArchiveError: one line naming the file and the problem: a missing field or file, rows that disagree,
            genotypes that do not fit the stated policy, a policy option missing or not supported.
    """
    files = qdax_files(path)
    if files is None:
        raise ArchiveError(f"{path}: not a QDax repertoire (expected an .npz, or genotypes.npy and its siblings)")
    layout = "qdax-npz" if "npz" in files else "qdax-0.4-npy"
    fields, names = _read_fields(files)
    genotypes, where = fields["genotypes"], names["genotypes"]
    fitnesses = _fitness_column(fields["fitnesses"], names["fitnesses"])
    descriptors, centroids = fields["descriptors"], fields.get("centroids")
    _check_rows(fields, names)

    backend = backend or DEFAULT_BACKEND[layout]
    spec = _stated_policy(where, genotypes.shape[1], descriptors.shape[1], env, backend, hidden_sizes, activation,
                          final_activation)
    filled = np.flatnonzero(~(np.isneginf(fitnesses)))
    if len(filled) == 0:
        raise ArchiveError(f"{names['fitnesses']}: every cell is empty (all fitnesses are -inf)")
    grid, tessellation = _grid(names, centroids, descriptors[filled], grid_dims, env)

    perm = genotype_permutation(spec)
    params = np.empty((len(filled), spec.num_params), np.float32)
    rows = max(1, (16 << 20) // max(4 * spec.num_params, 1))  # a memory-mapped .npy is read in 16 MB blocks
    for s in range(0, len(filled), rows):
        params[s : s + rows] = np.asarray(genotypes[filled[s : s + rows]], dtype=np.float32)[:, perm]
    n, obs = len(filled), spec.obs_dim
    metadata: dict[str, Any] = {
        "source_format": layout,
        "obs_normalizer": "none recorded (identity)",
        "qdax": {
            "cells": int(len(fitnesses)),
            "filled": int(n),
            "tessellation": tessellation,
            "policy": {"network": "qdax.core.neuroevolution.networks.networks.MLP", "hidden_sizes": list(spec.hidden_sizes),
                       "activation": spec.activation, "final_activation": None},
        },
    }
    return Archive(
        params=params,
        measures=np.asarray(descriptors[filled], np.float32),
        objectives=np.asarray(fitnesses[filled], np.float32),
        obs_mean=np.zeros((n, obs), np.float32),
        obs_var=np.ones((n, obs), np.float32),
        spec=spec,
        grid=grid,
        env=EnvInfo(env, backend, episode_length or 1000) if env else None,
        extras={"qdax_cell": filled.astype(np.int64)},
        metadata=metadata,
        source=str(path),
    )


# ----------------------------------------------------------------------------------------------------- reading
def _read_fields(files: dict[str, Path]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Each field's array and the name of the file (or ``file[key]``) it came from."""
    required = ("genotypes", "fitnesses", "descriptors")
    arrays: dict[str, np.ndarray] = {}
    names: dict[str, str] = {}
    if "npz" in files:
        npz = files["npz"]
        try:
            with np.load(npz, allow_pickle=False) as data:
                if not isinstance(data, np.lib.npyio.NpzFile):
                    raise ArchiveError(f"{npz}: holds one array, not the fields of a repertoire (an .npz from "
                                       "numpy.savez(path, genotypes=..., fitnesses=..., descriptors=...))")
                keys = list(data.files)
                missing = [k for k in required if k not in keys]
                if missing:
                    raise ArchiveError(
                        f"{npz}: no {', '.join(missing)} in the .npz (it has {', '.join(keys) or 'nothing'}; save the "
                        "repertoire's fields with numpy.savez(path, genotypes=..., fitnesses=..., descriptors=..., "
                        "centroids=...))"
                    )
                for k in FIELDS:
                    if k in keys:
                        arrays[k], names[k] = data[k], f"{npz}[{k}]"
        except ArchiveError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise ArchiveError(f"{npz}: cannot read as an .npz ({_reason(e)})") from None
        return arrays, names
    for field in FIELDS:
        p = files[field]
        if not p.exists():
            raise ArchiveError(
                f"{p}: no such file (QDax's repertoire.save writes {', '.join(f'{f}.npy' for f in FIELDS)} side by "
                "side; copy all four)"
            )
        try:
            arrays[field] = np.load(p, mmap_mode="r" if field == "genotypes" else None, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise ArchiveError(f"{p}: cannot read as a .npy array ({_reason(e)})") from None
        names[field] = str(p)
    return arrays, names


def _reason(e: BaseException) -> str:
    text = str(e).split("\n")[0]
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _fitness_column(fitnesses: np.ndarray, name: str) -> np.ndarray:
    f = np.asarray(fitnesses)
    if f.ndim == 2 and f.shape[1] == 1:
        f = f[:, 0]
    if f.ndim != 1:
        raise ArchiveError(f"{name}: fitnesses have shape {f.shape}; expected (cells,) or (cells, 1) (one objective)")
    if f.dtype.kind not in "fiu":
        raise ArchiveError(f"{name}: fitnesses are {f.dtype}, not numbers")
    return f.astype(np.float64)


def _check_rows(fields: dict[str, np.ndarray], names: dict[str, str]) -> None:
    genotypes = fields["genotypes"]
    if genotypes.ndim != 2 or genotypes.dtype.kind != "f":
        raise ArchiveError(
            f"{names['genotypes']}: genotypes are {genotypes.dtype} of shape {genotypes.shape}; expected floats of "
            "shape (cells, parameters), each cell's genotype ravelled with jax.flatten_util.ravel_pytree"
        )
    cells = genotypes.shape[0]
    for field in ("descriptors", "centroids"):
        a = fields.get(field)
        if a is not None and (a.ndim != 2 or a.dtype.kind not in "fiu"):
            raise ArchiveError(f"{names[field]}: {field} are {a.dtype} of shape {a.shape}; expected numbers of shape "
                               "(cells, descriptors)")
    for field in ("fitnesses", "descriptors", "centroids"):
        a = fields.get(field)
        if a is not None and a.shape[0] != cells:
            raise ArchiveError(
                f"{names[field]}: {a.shape[0]} rows, but {names['genotypes']} has {cells} (QDax keeps one row per "
                "cell in every field: the files are from different repertoires, or one is cut short)"
            )
    d, c = fields["descriptors"], fields.get("centroids")
    if c is not None and c.shape[1] != d.shape[1]:
        raise ArchiveError(f"{names['centroids']}: {c.shape[1]} values per centroid, but the descriptors have "
                           f"{d.shape[1]} ({names['descriptors']})")


def _stated_policy(
    where: str,
    length: int,
    measure_dim: int,
    env: str | None,
    backend: str,
    hidden_sizes: Sequence[int] | None,
    activation: str | None,
    final_activation: str | None,
) -> PolicySpec:
    """The policy the caller states, checked against the genotypes' length and the env's sizes."""
    if final_activation not in (None, "none") and final_activation != "tanh":
        raise ArchiveError(f"{where}: final activation {final_activation!r} is not supported (only none)")
    if final_activation == "tanh":
        raise ArchiveError(
            f"{where}: QDax policies with final_activation=tanh cannot be read: the project's actors end in a linear "
            "layer whose actions the env clips to [-1, 1], and tanh(x) is not clip(x) (only --final-activation none, "
            "the MLP's default, is supported)"
        )
    missing = [name for name, value in (("--hidden-sizes", hidden_sizes), ("--activation", activation),
                                         ("--final-activation", final_activation)) if value is None]
    if missing:
        raise ArchiveError(
            f"{where}: a QDax genotype does not record its network; state it with --hidden-sizes, --activation and "
            f"--final-activation (missing: {', '.join(missing)}; QDax's MLP(layer_sizes=(64, 64, action_size)) is "
            "--hidden-sizes 64 64 --activation relu --final-activation none; in Python: hidden_sizes=, activation=, "
            "final_activation=)"
        )
    if activation not in ("relu", "tanh"):
        raise ArchiveError(f"{where}: activation {activation!r} is not supported (relu or tanh)")
    hs = tuple(int(h) for h in hidden_sizes)
    table = BRAX_V1_ENV_SHAPES if backend == "brax-v1" else ENV_SHAPES
    what = "Brax v1 " if backend == "brax-v1" else ""
    fits = sorted(name for name, (o, a, m) in table.items()
                  if m == measure_dim and PolicySpec(o, a, hs, has_logstd=False).num_params == length)
    if env is None:
        hint = f"its genotypes fit the {what}sizes of {' and '.join(fits)}" if fits else \
            f"no {what}env's sizes fit genotypes of length {length} with hidden {hs}: check --hidden-sizes"
        raise ArchiveError(f"{where}: a QDax repertoire does not record its env; pass --env ({hint})")
    if env not in table:
        raise ArchiveError(f"{where}: no {what}sizes known for env {env!r} (known: {', '.join(sorted(table))}; "
                           "pass --backend)")
    obs, act, measures = table[env]
    spec = PolicySpec(obs, act, hs, activation, has_logstd=False)  # type: ignore[arg-type]
    if spec.num_params != length:
        also = f"; the lengths fit {' and '.join(fits)}" if fits else ""
        raise ArchiveError(
            f"{where}: genotypes have {length} values per cell, but QDax's MLP with obs {obs}, hidden "
            f"{'x'.join(map(str, hs))} and act {act} ({env}{', Brax v1' if what else ''}) has {spec.num_params} "
            f"(check --hidden-sizes and --env{also})"
        )
    return spec


# -------------------------------------------------------------------------------------------------------- grid
def _grid(
    names: dict[str, str],
    centroids: np.ndarray | None,
    descriptors: np.ndarray,
    grid_dims: Sequence[int] | None,
    env: str | None,
) -> tuple[GridSpec, str]:
    """The measure grid: the centroids' own when they are a Euclidean grid, else the stated or the env's grid over
    the unit box (or, for descriptors outside it, the box around the centroids and descriptors)."""
    k = descriptors.shape[1]
    regular = _euclidean_grid(np.asarray(centroids, np.float64)) if centroids is not None else None
    if regular is not None:
        dims, lower, upper = regular
        if grid_dims is not None:
            _check_dims(names["descriptors"], grid_dims, k)
            dims = tuple(grid_dims)
        return GridSpec(dims, lower, upper), "euclidean grid " + "x".join(map(str, regular[0]))
    if grid_dims is not None:
        _check_dims(names["descriptors"], grid_dims, k)
        dims, given = tuple(grid_dims), "stated"
    elif env in DEFAULT_GRID_DIMS and len(DEFAULT_GRID_DIMS[env]) == k:
        dims, given = DEFAULT_GRID_DIMS[env], f"{env}'s default"
    else:
        raise ArchiveError(
            f"{names.get('centroids', names['descriptors'])}: the centroids are not a Euclidean grid (a CVT), so the "
            f"measure grid is unknown; pass --grid-dims with {k} value(s)"
        )
    points = descriptors if centroids is None else np.concatenate([centroids, descriptors])
    points = np.asarray(points, np.float64)
    lo, hi = points.min(0), points.max(0)
    if (lo >= 0).all() and (hi <= 1).all():
        lower, upper, box = (0.0,) * k, (1.0,) * k, "unit box"
    else:
        if (hi <= lo).any():
            d = int(np.flatnonzero(hi <= lo)[0])
            raise ArchiveError(f"{names['descriptors']}: descriptor {d} takes one value only ({lo[d]:g}): no grid spans it")
        lower, upper, box = tuple(lo), tuple(hi), "box around the centroids and descriptors"
    kind = "cvt" if centroids is not None else "no centroids"
    return GridSpec(dims, lower, upper), f"{kind}; {given} grid {'x'.join(map(str, dims))} over the {box}"


def _check_dims(where: str, grid_dims: Sequence[int], k: int) -> None:
    if len(grid_dims) != k:
        raise ArchiveError(f"{where}: --grid-dims gives {len(grid_dims)} dims but the descriptors have {k} (give one "
                           "value per descriptor)")


def _euclidean_grid(centroids: np.ndarray) -> tuple[tuple[int, ...], tuple[float, ...], tuple[float, ...]] | None:
    """``(dims, lower, upper)`` when the centroids are the cell centres of a regular grid (QDax's
    ``compute_euclidean_centroids``), else ``None``."""
    if centroids.ndim != 2 or len(centroids) < 2 or not np.isfinite(centroids).all():
        return None
    dims, lower, upper = [], [], []
    for column in centroids.T:
        values = np.unique(np.round(column.astype(np.float32), 5))
        n = len(values)
        if n < 2:
            return None
        step = (column.max() - column.min()) / (n - 1)
        if not np.allclose(np.diff(values), step, rtol=1e-3, atol=2e-5):
            return None
        dims.append(n)
        lower.append(_snap(float(column.min() - step / 2)))
        upper.append(_snap(float(column.max() + step / 2)))
    if int(np.prod(dims)) != len(centroids):
        return None
    if len(np.unique(np.round(centroids.astype(np.float32), 5), axis=0)) != len(centroids):
        return None
    return tuple(dims), tuple(lower), tuple(upper)


def _snap(x: float) -> float:
    """A bound derived from float32 centres, with the rounding noise below 1e-6 removed (0.0, not 1.5e-8)."""
    r = round(x, 6)
    return r if abs(x - r) < 1e-6 else x
