"""Readers for the archive files QD tools write, and the one entry point :func:`load_archive`.

Supported inputs:

- the native format (:mod:`lightning_pdiff.archive.native`), safe to open from anyone;
- PPGA's pickled DataFrames (pyribs 0.4 layout: ``index, measure_i, objective, solution_i, metadata`` where
  ``metadata`` is ``{"traj_length": ..., "obs_normalizer": <state dict or NormalizeObservation object>}``);
- pyribs >= 0.7 data: a pickled archive object, a pickled ``ArchiveDataFrame`` (``measures_i, objective,
  solution_i, index, threshold, <extra>_i``), or the same DataFrame saved as CSV (no pickle involved);
- QDax repertoires (:mod:`lightning_pdiff.archive.qdax`): the four ``.npy`` files of QDax 0.4's
  ``repertoire.save``, or an ``.npz`` of the same fields, with the policy network stated by the caller.

Pickles run arbitrary code when opened, so they are read only when the caller passes ``trust_pickle=True``.
"""

from __future__ import annotations

import os
import pickle
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from lightning_pdiff.archive.archive import (
    BRAX_V1_ENV_SHAPES,
    DEFAULT_GRID_DIMS,
    ENV_SHAPES,
    Archive,
    ArchiveError,
    EnvInfo,
    GridSpec,
    check_env_shapes,
)
from lightning_pdiff.archive.native import is_native, load_archive_native
from lightning_pdiff.archive.qdax import load_qdax, qdax_files
from lightning_pdiff.archive.spec import PolicySpec

#: Observation and action sizes of the Brax v1 envs PPGA's archives were made on.
PPGA_ENV_DIMS: dict[str, tuple[int, int]] = {name: (obs, act) for name, (obs, act, _) in BRAX_V1_ENV_SHAPES.items()}

_PICKLE_MAGIC = b"\x80"
#: Per-elite DataFrame columns that must be numbers (others, e.g. labels, are kept as they are).
_NUMERIC_EXTRAS = frozenset({"obs_mean", "obs_var", "traj_length", "traj_lengths"})


class UntrustedPickleError(ArchiveError):
    """A pickle was found but the caller did not opt in to opening it."""


def load_archive(
    path: str | os.PathLike,
    *,
    trust_pickle: bool = False,
    env: str | None = None,
    backend: str | None = None,
    episode_length: int | None = None,
    grid_dims: Sequence[int] | None = None,
    hidden_sizes: Sequence[int] | None = None,
    activation: Literal["tanh", "relu"] | None = None,
    final_activation: Literal["none", "tanh"] | None = None,
    nonfinite: Literal["raise", "drop"] = "raise",
    mmap: bool = True,
) -> Archive:
    """Read any supported archive file and validate it.

    Args:
        path: Native ``.safetensors``, a PPGA/pyribs pickle, a pyribs DataFrame CSV, or a QDax repertoire (an
            ``.npz``, or the folder, ``save`` prefix or one file of QDax 0.4's four ``.npy`` files).
        trust_pickle: Allow unpickling (runs code from the file: only for files you trust).
        env: Env name for files that do not record it (PPGA, pyribs); overrides nothing in native files.
        backend: Backend for files that do not record it (PPGA and QDax 0.4 ``.npy`` default ``brax-v1``; pyribs
            and QDax ``.npz`` default ``spring``).
        episode_length: Episode length for files that do not record it (default 1000); positive.
        grid_dims: Grid for files that do not record it (default: the paper's grid for ``env``).
        hidden_sizes: Hidden widths of the policies, for files that do not record them (PPGA and pyribs default
            ``(128, 128)``; QDax: required).
        activation: Hidden nonlinearity of the policies, for files that do not record it (PPGA and pyribs default
            ``"tanh"``; QDax: required, its MLP's default is ``"relu"``).
        final_activation: QDax: the MLP's ``final_activation``, required; only ``"none"`` can be read.
        nonfinite: ``"raise"`` on NaN/Inf values, or ``"drop"`` those elites with a warning.
        mmap: Memory-map native archives' parameters.

    Raises:
        ArchiveError: with the file name and the problem, for anything that is not a usable archive, including
            policies whose sizes do not fit the env the file records (:func:`~lightning_pdiff.archive.archive.check_env_shapes`).
        UntrustedPickleError: a pickle without ``trust_pickle=True``.
        ValueError: ``episode_length`` is zero or negative.
    """
    if episode_length is not None and episode_length <= 0:
        raise ValueError(f"episode_length: {episode_length} is not a positive number of steps (leave it out to use "
                         "the file's, or 1000 where the file does not say)")
    p = Path(path)
    qdax = qdax_files(p)
    if qdax is not None:
        archive = load_qdax(p, env=env, backend=backend, episode_length=episode_length, grid_dims=grid_dims,
                            hidden_sizes=hidden_sizes, activation=activation, final_activation=final_activation)
        check_env_shapes(archive)
        return archive.validate(nonfinite=nonfinite)
    if not p.exists():
        raise ArchiveError(f"{p}: no such file" + ("" if p.is_absolute() else f" (relative to {Path.cwd()})"))
    if p.is_dir():
        raise ArchiveError(f"{p}: is a directory, expected an archive file")
    if p.stat().st_size == 0:
        raise ArchiveError(f"{p}: file is empty")
    hints = _Hints(env, backend, episode_length, grid_dims, tuple(hidden_sizes or (128, 128)), activation or "tanh")

    with open(p, "rb") as f:
        magic = f.read(1)
    if is_native(p):
        archive = load_archive_native(p, mmap=mmap)
    elif p.suffix == ".safetensors":
        archive = load_archive_native(p, mmap=mmap)  # raises the precise header problem
    elif p.suffix == ".csv":
        archive = _from_dataframe(_read_csv(p), p, hints, csv=True)
    elif magic == _PICKLE_MAGIC or p.suffix in (".pkl", ".pickle", ".pd"):
        archive = _from_pickle(p, trust_pickle, hints)
    else:
        raise ArchiveError(f"{p}: unrecognised archive format (expected .safetensors, .csv, a pickle, or a QDax "
                           "repertoire: an .npz or genotypes.npy and its siblings)")
    check_env_shapes(archive)
    return archive.validate(nonfinite=nonfinite)


class _Hints:
    """Facts the caller supplies for files that do not record them."""

    def __init__(
        self,
        env: str | None,
        backend: str | None,
        episode_length: int | None,
        grid_dims: Sequence[int] | None,
        hidden_sizes: tuple[int, ...],
        activation: Literal["tanh", "relu"] = "tanh",
    ) -> None:
        self.env, self.backend, self.episode_length = env, backend, episode_length
        self.grid_dims = tuple(grid_dims) if grid_dims else None
        self.hidden_sizes, self.activation = hidden_sizes, activation

    def env_info(self, default_backend: str) -> EnvInfo | None:
        if self.env is None:
            return None
        return EnvInfo(self.env, self.backend or default_backend, self.episode_length or 1000)

    def grid(self, path: Path, measure_dim: int, measure_columns: Sequence[str] | None = None) -> GridSpec:
        dims = self.grid_dims
        given = "grid_dims (CLI: --grid-dims)"
        if dims is None and self.env in DEFAULT_GRID_DIMS:
            dims, given = DEFAULT_GRID_DIMS[self.env], f"the default grid of {self.env}"
        if dims is None:
            raise ArchiveError(f"{path}: the file does not record its grid; pass grid_dims (CLI: --grid-dims)")
        if len(dims) != measure_dim:
            if measure_columns:
                found = f"{measure_dim} measure column(s) ({', '.join(measure_columns)})"
                prefix = measure_columns[0].rsplit("_", 1)[0]
                if len(dims) > measure_dim:
                    problem = f"column {prefix}_{measure_dim} is missing"
                else:
                    problem = f"{given} gives only {len(dims)} dims"
                raise ArchiveError(
                    f"{path}: {problem}: the file has {found} but {given} is the grid {tuple(dims)} of "
                    f"{len(dims)} dims (pass --grid-dims with one value per measure column)"
                )
            raise ArchiveError(f"{path}: grid {tuple(dims)} has {len(dims)} dims but the elites have {measure_dim} measures")
        return GridSpec.unit(dims)


# ---------------------------------------------------------------------------------------------------- pickle
def _from_pickle(path: Path, trust_pickle: bool, hints: _Hints) -> Archive:
    if not trust_pickle:
        raise UntrustedPickleError(
            f"{path}: is a pickle, and opening a pickle runs code stored in it (if you trust this file, pass "
            "--trust-pickle, or trust_pickle=True: in a pdiff fit config data.init_args.trust_pickle: true; "
            "better, convert it once with `pdiff archive convert SRC DST.safetensors --trust-pickle` and use the "
            "safe copy)"
        )
    try:
        obj = _unpickle(path)
    except (pickle.UnpicklingError, EOFError, ValueError, AttributeError, ImportError, IndexError) as e:
        raise ArchiveError(f"{path}: cannot unpickle ({type(e).__name__}: {e}); the file may be truncated or corrupt") from None

    import pandas as pd

    if isinstance(obj, pd.DataFrame):
        return _from_dataframe(obj, path, hints)
    if _is_pyribs_archive(obj):
        return _from_pyribs_archive(obj, path, hints)
    raise ArchiveError(f"{path}: pickle holds a {type(obj).__name__}, not a DataFrame or pyribs archive")


def _unpickle(path: Path) -> Any:
    # pandas.read_pickle handles DataFrames pickled by older pandas; torch may be needed for tensors inside
    # PPGA's metadata, which plain unpickling imports on demand.
    import pandas as pd

    try:
        return pd.read_pickle(path)
    except (pickle.UnpicklingError, EOFError):
        raise
    except Exception:
        with open(path, "rb") as f:
            return pickle.load(f)


def _is_pyribs_archive(obj: Any) -> bool:
    try:
        from ribs.archives import ArchiveBase
    except ImportError:  # pragma: no cover - ribs is a dependency
        return False
    return isinstance(obj, ArchiveBase)


def _from_pyribs_archive(obj: Any, path: Path, hints: _Hints) -> Archive:
    from ribs.archives import GridArchive

    if not isinstance(obj, GridArchive):
        raise ArchiveError(f"{path}: only pyribs GridArchive objects are supported, got {type(obj).__name__}")
    data = obj.data()
    grid = GridSpec(tuple(obj.dims), tuple(obj.lower_bounds), tuple(obj.upper_bounds))
    columns = {
        "solution": np.asarray(data["solution"]),
        "measures": np.asarray(data["measures"]),
        "objective": np.asarray(data["objective"]),
    }
    extra = {k: np.asarray(v) for k, v in data.items() if k not in ("solution", "measures", "objective", "index", "threshold")}
    return _assemble(path, columns, extra, grid, hints, default_backend="spring", metadata={"source_format": "pyribs-archive"})


# ------------------------------------------------------------------------------------------------ dataframes
def _read_csv(path: Path) -> Any:
    import pandas as pd

    try:
        return pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise ArchiveError(f"{path}: cannot parse CSV ({e})") from None


def _numbered(columns: Sequence[str], prefix: str) -> list[str]:
    pat = re.compile(rf"^{re.escape(prefix)}_(\d+)$")
    found = [(int(m.group(1)), c) for c in columns if (m := pat.match(str(c)))]
    found.sort()
    indices = [i for i, _ in found]
    if indices != list(range(len(found))):
        gap = next(i for i in range(indices[-1] + 1) if i not in indices)
        raise ValueError(
            f"column {prefix}_{gap} is missing (the file has {len(found)} {prefix}_i columns up to "
            f"{prefix}_{indices[-1]})"
        )
    return [c for _, c in found]


def _numeric(df: Any, cols: Sequence[str], path: Path, csv: bool) -> np.ndarray:
    """``df[cols]`` as float32; a cell that is not a number is named by column and row."""
    try:
        return df[list(cols)].to_numpy(dtype=np.float32)
    except (TypeError, ValueError):
        pass
    import pandas as pd

    for c in cols:
        column = df[c]
        bad = (pd.to_numeric(column, errors="coerce").isna() & column.notna()).to_numpy()
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            where = f"row {r}" + (f" (line {r + 2} of the file)" if csv else "")
            raise ArchiveError(
                f"{path}: column {c}, {where}: {column.iloc[r]!r} is not a number (fix or drop that row)"
            )
    raise ArchiveError(f"{path}: columns {cols[0]}..{cols[-1]} hold values that are not numbers")


def _from_dataframe(df: Any, path: Path, hints: _Hints, csv: bool = False) -> Archive:
    cols = [str(c) for c in df.columns]
    try:
        sol_cols = _numbered(cols, "solution")
        ppga = bool(_numbered(cols, "measure"))
        meas_cols = _numbered(cols, "measure") if ppga else _numbered(cols, "measures")
    except ValueError as e:
        raise ArchiveError(f"{path}: {e}") from None
    missing = [name for name, have in (("solution_i", sol_cols), ("measure(s)_i", meas_cols)) if not have]
    if "objective" not in cols:
        missing.append("objective")
    if missing:
        raise ArchiveError(f"{path}: missing columns {missing} (found: {cols[:8]}{'...' if len(cols) > 8 else ''})")

    columns = {
        "solution": _numeric(df, sol_cols, path, csv),
        "measures": _numeric(df, meas_cols, path, csv),
        "objective": _numeric(df, ["objective"], path, csv)[:, 0],
    }
    extra: dict[str, np.ndarray] = {}
    if ppga:
        if "metadata" in cols:
            extra.update(_ppga_metadata(df["metadata"].tolist(), path))
        source = "ppga-dataframe"
    else:
        for name in sorted({c.rsplit("_", 1)[0] for c in cols if re.match(r"^.+_\d+$", c)} - {"solution", "measures"}):
            try:
                numbered = _numbered(cols, name)
            except ValueError as e:
                raise ArchiveError(f"{path}: {e}") from None
            extra[name] = _numeric(df, numbered, path, csv) if name in _NUMERIC_EXTRAS else df[numbered].to_numpy()
        for c in cols:
            if c not in ("objective", "index", "threshold") and not re.match(r"^.+_\d+$", c):
                extra[c] = _numeric(df, [c], path, csv)[:, 0] if c in _NUMERIC_EXTRAS else df[c].to_numpy()
        source = "pyribs-dataframe"
    return _assemble(
        path, columns, extra, None, hints, default_backend="brax-v1" if ppga else "spring",
        metadata={"source_format": source}, measure_columns=meas_cols,
    )


def _ppga_metadata(rows: list[Any], path: Path) -> dict[str, np.ndarray]:
    """Trajectory lengths and obs normalisers from PPGA's per-elite metadata dicts."""
    lengths, means, vars_ = [], [], []
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise ArchiveError(f"{path}: metadata of row {i} is a {type(row).__name__}, expected a dict")
        if "traj_length" in row:
            lengths.append(float(np.asarray(_to_numpy(row["traj_length"])).reshape(-1)[0]))
        norm = row.get("obs_normalizer")
        if norm is not None:
            m, v = _normalizer_stats(norm, path, i)
            means.append(m)
            vars_.append(v)
    out: dict[str, np.ndarray] = {}
    if lengths and len(lengths) == len(rows):
        out["traj_length"] = np.asarray(lengths)
    if means:
        if len(means) != len(rows):
            raise ArchiveError(f"{path}: only {len(means)} of {len(rows)} elites have an obs normaliser")
        out["obs_mean"] = np.stack(means)
        out["obs_var"] = np.stack(vars_)
    return out


def _normalizer_stats(norm: Any, path: Path, row: int) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(norm, dict):
        for mk, vk in (("obs_rms.mean", "obs_rms.var"), ("mean", "var")):
            if mk in norm and vk in norm:
                return _to_numpy(norm[mk]).reshape(-1), _to_numpy(norm[vk]).reshape(-1)
        raise ArchiveError(f"{path}: obs normaliser of row {row} has keys {sorted(norm)}, expected obs_rms.mean/var")
    rms = getattr(norm, "obs_rms", norm)
    if hasattr(rms, "mean") and hasattr(rms, "var"):
        return _to_numpy(rms.mean).reshape(-1), _to_numpy(rms.var).reshape(-1)
    raise ArchiveError(f"{path}: obs normaliser of row {row} is a {type(norm).__name__} without obs_rms.mean/var")


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float32)


# ------------------------------------------------------------------------------------------------- assembly
def _assemble(
    path: Path,
    columns: dict[str, np.ndarray],
    extra: dict[str, np.ndarray],
    grid: GridSpec | None,
    hints: _Hints,
    default_backend: str,
    metadata: dict[str, Any],
    measure_columns: Sequence[str] | None = None,
) -> Archive:
    solutions, measures, objectives = columns["solution"], columns["measures"], columns["objective"]
    n, num_params = solutions.shape
    if n == 0:
        raise ArchiveError(f"{path}: the archive is empty (no elites)")
    obs_mean = extra.pop("obs_mean", None)
    obs_var = extra.pop("obs_var", None)
    traj = extra.pop("traj_length", None)
    if traj is None:
        traj = extra.pop("traj_lengths", None)

    if obs_mean is not None:
        obs_dim = obs_mean.shape[1]
    elif hints.env in PPGA_ENV_DIMS and default_backend == "brax-v1":
        obs_dim = PPGA_ENV_DIMS[hints.env][0]
    else:
        obs_dim = _obs_dim_for_env(hints.env, path)
    try:
        spec = PolicySpec.infer(num_params, obs_dim, hints.hidden_sizes, activation=hints.activation)
    except ValueError as e:
        raise ArchiveError(f"{path}: {e}") from None

    if obs_mean is None:
        # No normaliser recorded: the identity normaliser (mean 0, var 1) leaves observations unchanged.
        obs_mean = np.zeros((n, obs_dim), np.float32)
        obs_var = np.ones((n, obs_dim), np.float32)
        metadata = {**metadata, "obs_normalizer": "none recorded (identity)"}
    if grid is None:
        grid = hints.grid(path, measures.shape[1], measure_columns)
    elif grid.measure_dim != measures.shape[1]:
        raise ArchiveError(f"{path}: grid has {grid.measure_dim} dims but the elites have {measures.shape[1]} measures")
    labels = None
    if "label" in extra:
        labels = [str(x) for x in extra.pop("label")]
    return Archive(
        params=np.ascontiguousarray(solutions, dtype=np.float32),
        measures=measures.astype(np.float32),
        objectives=objectives.astype(np.float32),
        obs_mean=np.asarray(obs_mean, np.float32),
        obs_var=np.asarray(obs_var, np.float32),
        spec=spec,
        grid=grid,
        env=hints.env_info(default_backend),
        traj_lengths=None if traj is None else np.asarray(traj).astype(np.int32),
        labels=labels,
        extras={k: v for k, v in extra.items() if np.asarray(v).dtype.kind in "fiub"},
        metadata=metadata,
        source=str(path),
    )


def _obs_dim_for_env(env: str | None, path: Path) -> int:
    if env is None:
        raise ArchiveError(
            f"{path}: the file records no obs normaliser, so the obs size is unknown; pass env (CLI: --env)"
        )
    if env not in ENV_SHAPES:
        raise ArchiveError(f"{path}: unknown env {env!r} (known: {', '.join(sorted(ENV_SHAPES))})")
    return ENV_SHAPES[env][0]
