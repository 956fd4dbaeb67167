"""LightningDataModules over archive files: one for the VAE, one for the latent diffusion model.

Both read any file :func:`lightning_pdiff.archive.load_archive` accepts, split the elites deterministically
into train/val, and compute per-parameter normalisation statistics on the training split. The model fetches
those statistics in its ``setup`` (``trainer.datamodule.param_stats``) and stores them as buffers, so they are
saved in its checkpoint and decoding never depends on the data module again.

``batch_size`` is the global batch: under DDP each of the ``W`` processes loads ``batch_size / W`` elites per
step, so a config gives the same optimisation on one device or eight.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from lightning_pdiff.archive import Archive, ArchiveError, EnvInfo, GridSpec, PolicySpec, load_archive
from lightning_pdiff.archive.files import write_atomic


@dataclasses.dataclass(frozen=True)
class ParamStats:
    """Per-parameter z-score statistics of the training split.

    Attributes:
        mean: ``(num_params,)`` float32.
        std: ``(num_params,)`` float32; constant parameters get 1 so normalising never divides by zero.
    """

    mean: torch.Tensor
    std: torch.Tensor

    @classmethod
    def compute(cls, params: np.ndarray, indices: np.ndarray, chunk: int = 2048,
                chunk_bytes: int = 64 << 20) -> ParamStats:
        """Mean and std over ``params[indices]`` in float64, read in sorted chunks (memory-map friendly) of at
        most ``chunk`` rows and ``chunk_bytes`` bytes as float64, squared in place: the memory it needs does not
        grow with the archive (2,048 humanoid rows were 785 MB, twice over with their squares)."""
        idx = np.sort(np.asarray(indices))
        total = np.zeros(params.shape[1], np.float64)
        total_sq = np.zeros(params.shape[1], np.float64)
        rows = max(1, min(chunk, chunk_bytes // (8 * max(params.shape[1], 1))))
        for s in range(0, len(idx), rows):
            block = np.asarray(params[idx[s : s + rows]], dtype=np.float64)
            total += block.sum(0)
            np.square(block, out=block)
            total_sq += block.sum(0)
        n = max(len(idx), 1)
        mean = total / n
        std = np.sqrt(np.maximum(total_sq / n - mean**2, 0.0))
        std = np.where(std < 1e-6, 1.0, std)
        return cls(torch.from_numpy(mean.astype(np.float32)), torch.from_numpy(std.astype(np.float32)))


def read_partial_labels(path: str | Path, num_elites: int) -> dict[int, str]:
    """Read a label file in the research code's form, ``{elite index: label}``, for some or all elites."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ArchiveError(f"{path}: cannot read labels ({e})") from None
    if not isinstance(raw, dict) or not raw:
        raise ArchiveError(f"{path}: labels must be a non-empty JSON object mapping elite index to label")
    try:
        by_index = {int(k): str(v) for k, v in raw.items()}
    except ValueError:
        raise ArchiveError(f"{path}: label keys must be elite indices") from None
    outside = sorted(i for i in by_index if not 0 <= i < num_elites)
    if outside:
        raise ArchiveError(f"{path}: elite index {outside[0]} is outside the archive's {num_elites} elites")
    return by_index


def load_labels_json(path: str | Path, num_elites: int) -> list[str]:
    """Read the research code's label file: a JSON object ``{elite index: label}`` covering every elite."""
    path = Path(path)
    by_index = read_partial_labels(path, num_elites)
    missing = sorted(set(range(num_elites)) - by_index.keys())
    if missing:
        raise ArchiveError(f"{path}: no label for {len(missing)} elite(s) (first: {missing[0]})")
    return [by_index[i] for i in range(num_elites)]


def save_labels_json(labels: list[str], path: str | Path) -> None:
    """Write labels in the research code's JSON form ``{elite index: label}`` (atomically: a failed write leaves
    the file that was there)."""
    write_atomic(path, json.dumps({str(i): s for i, s in enumerate(labels)}, indent=1))


def record_archive(module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
    """Put the trainer's data module's :attr:`ArchiveDataModule.archive_record` in a checkpoint being saved
    (``checkpoint["archive"]``), so the checkpoint finds its archive from any folder."""
    try:
        datamodule = module.trainer.datamodule
    except RuntimeError:  # not attached to a trainer
        return
    if isinstance(datamodule, ArchiveDataModule):
        checkpoint["archive"] = dict(datamodule.archive_record)


def elite_batch(archive: Archive, indices: np.ndarray, device: torch.device | str = "cpu") -> dict[str, Any]:
    """The elites at ``indices`` as one batch in the DataModules' format."""
    sub = archive.select(indices)
    batch: dict[str, Any] = {
        "params": torch.from_numpy(sub.params).to(device),
        "obs_mean": torch.from_numpy(np.asarray(sub.obs_mean, np.float32)).to(device),
        "obs_var": torch.from_numpy(np.asarray(sub.obs_var, np.float32)).to(device),
        "measures": torch.from_numpy(np.asarray(sub.measures, np.float32)).to(device),
        "objective": torch.from_numpy(np.asarray(sub.objectives, np.float32)).to(device),
        "index": torch.from_numpy(np.asarray(indices, np.int64)).to(device),
    }
    if sub.labels is not None:
        batch["label"] = list(sub.labels)
    return batch


class ArchiveDataset(Dataset):
    """Elites of an archive as dicts of tensors.

    Each item has ``params (P,)``, ``obs_mean (obs,)``, ``obs_var (obs,)`` (unless ``with_policies`` is off),
    ``measures (k,)``, ``objective ()``, ``index ()`` (row in the archive) and, when ``with_labels``, ``label``
    (str).
    """

    def __init__(self, archive: Archive, indices: np.ndarray, with_labels: bool = False,
                 with_policies: bool = True) -> None:
        if with_labels and archive.labels is None:
            raise ArchiveError(f"{archive.source or 'archive'}: has no text labels (pass a labels JSON file)")
        self.archive = archive
        self.indices = np.asarray(indices, dtype=np.int64)
        self.with_labels = with_labels
        self.with_policies = with_policies

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Any]:
        a, j = self.archive, int(self.indices[i])
        item: dict[str, Any] = {}
        if self.with_policies:
            item.update(
                params=torch.from_numpy(np.array(a.params[j], dtype=np.float32)),
                obs_mean=torch.from_numpy(np.array(a.obs_mean[j], dtype=np.float32)),
                obs_var=torch.from_numpy(np.array(a.obs_var[j], dtype=np.float32)),
            )
        item.update(
            measures=torch.from_numpy(np.array(a.measures[j], dtype=np.float32)),
            objective=torch.tensor(float(a.objectives[j])),
            index=torch.tensor(j),
        )
        if self.with_labels:
            item["label"] = a.labels[j]
        return item


class ArchiveDataModule(L.LightningDataModule):
    """Common base: reads the archive at construction so its facts can be linked into the model.

    Args:
        archive_path: Any file :func:`~lightning_pdiff.archive.load_archive` reads.
        batch_size: Global batch size (divided across DDP processes).
        num_workers: DataLoader workers per process.
        val_fraction: Share of elites held out for validation (at least one).
        split_seed: Seed of the train/val permutation.
        trust_pickle: Allow reading pickled archives (PPGA, pyribs): only for files you trust.
        nonfinite: ``"raise"`` on NaN/Inf elites or ``"drop"`` them.
        env: Env name for files that do not record it.
        grid_dims: Grid for files that do not record it.
        labels_path: Optional JSON ``{elite index: label}`` overriding the archive's labels.
        policy_hidden_sizes: Policy hidden widths, for files that do not record them (required for a QDax
            repertoire; :func:`~lightning_pdiff.archive.load_archive`'s ``hidden_sizes``, named apart from the
            model's ``hidden_sizes``, which the archive's policies set).
        policy_activation: Policy hidden nonlinearity, for files that do not record it (required for a QDax
            repertoire).
        policy_final_activation: A QDax repertoire's MLP ``final_activation`` (required for one; only ``"none"``).
    """

    with_labels: bool = False
    #: Whether batches carry each elite's policy (``params``, ``obs_mean``, ``obs_var``).
    with_policies: bool = True

    def __init__(
        self,
        archive_path: str,
        batch_size: int = 32,
        num_workers: int = 0,
        val_fraction: float = 0.1,
        split_seed: int = 0,
        trust_pickle: bool = False,
        nonfinite: Literal["raise", "drop"] = "raise",
        env: str | None = None,
        grid_dims: list[int] | None = None,
        labels_path: str | None = None,
        policy_hidden_sizes: list[int] | None = None,
        policy_activation: Literal["tanh", "relu"] | None = None,
        policy_final_activation: Literal["none", "tanh"] | None = None,
    ) -> None:
        super().__init__()
        if batch_size <= 0:
            raise ValueError(
                f"batch_size: {batch_size} is not a positive number of elites (set data.init_args.batch_size to the "
                "global batch, e.g. 32)"
            )
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(
                f"val_fraction: {val_fraction} is outside [0, 1) (set data.init_args.val_fraction to the share of "
                "elites held out for validation, e.g. 0.1, or 0 for none)"
            )
        self.save_hyperparameters()
        #: Where the archive was read from, saved in the models' checkpoints: the path as given (relative to the
        #: folder training ran in) and the absolute path, so a checkpoint finds its archive from any folder; and
        #: the env the archive records (``"env"``, absent when it records none).
        self.archive_record: dict[str, str] = {
            "path": str(archive_path),
            "absolute": str(Path(archive_path).resolve()),
        }
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.val_fraction = val_fraction
        self.split_seed = split_seed
        self.archive = load_archive(
            archive_path, trust_pickle=trust_pickle, nonfinite=nonfinite, env=env, grid_dims=grid_dims,
            hidden_sizes=policy_hidden_sizes, activation=policy_activation, final_activation=policy_final_activation,
        )
        if self.archive.env is not None:
            # The env the model is trained for: the evaluation commands refuse an archive of another env.
            self.archive_record["env"] = self.archive.env.name
        if labels_path is not None:
            self.archive.labels = load_labels_json(labels_path, len(self.archive))
        n = len(self.archive)
        n_val = max(1, math.ceil(n * val_fraction)) if val_fraction > 0 else 0
        if n - n_val < 1:
            raise ArchiveError(f"{archive_path}: {n} elite(s) are too few for a train/val split")
        perm = np.random.default_rng(split_seed).permutation(n)
        self.val_indices = np.sort(perm[:n_val])
        self.train_indices = np.sort(perm[n_val:])
        self._param_stats: ParamStats | None = None
        self._per_device_batch = batch_size

    # ------------------------------------------------------------- facts for the model
    @property
    def policy_spec(self) -> PolicySpec:
        return self.archive.spec

    @property
    def env_info(self) -> EnvInfo | None:
        return self.archive.env

    @property
    def grid(self) -> GridSpec:
        return self.archive.grid

    @property
    def measure_dim(self) -> int:
        return self.archive.measure_dim

    @property
    def param_stats(self) -> ParamStats:
        """Normalisation statistics of the training split (computed once)."""
        if self._param_stats is None:
            self._param_stats = ParamStats.compute(self.archive.params, self.train_indices)
        return self._param_stats

    # ------------------------------------------------------------- Lightning hooks
    def setup(self, stage: str | None = None) -> None:
        world = self.trainer.world_size if self.trainer is not None else 1
        if self.batch_size % world:
            raise ValueError(f"batch_size {self.batch_size} is not divisible by the {world} DDP processes")
        self._per_device_batch = self.batch_size // world

    def _loader(self, indices: np.ndarray, shuffle: bool) -> DataLoader:
        return DataLoader(
            ArchiveDataset(self.archive, indices, with_labels=self.with_labels, with_policies=self.with_policies),
            batch_size=self._per_device_batch,
            shuffle=shuffle,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_indices, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_indices if len(self.val_indices) else self.train_indices, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self.val_dataloader()

    def predict_dataloader(self) -> DataLoader:
        return self._loader(np.arange(len(self.archive)), shuffle=False)


class PolicyDataModule(ArchiveDataModule):
    """Data for the VAE: each batch holds ``params (B, P)``, ``obs_mean``/``obs_var (B, obs)``, ``measures``,
    ``objective`` and ``index``."""


class LatentDataModule(ArchiveDataModule):
    """Data for the latent diffusion model: as :class:`PolicyDataModule`, plus ``label`` (list of B strings)
    when ``use_labels`` is set (labels from the archive or ``labels_path``). The other arguments are
    :class:`ArchiveDataModule`'s.

    Args:
        use_labels: Batches carry the elites' text labels (text conditioning).
        load_policies: Batches carry the elites' policies (``params``, ``obs_mean``, ``obs_var``). A model that
            caches its latents (``cache_latents``, the default) reads the policies once, when it encodes the
            archive at the start of fitting, and needs only ``index`` and the conditions from a batch: ``False``
            spares reading every elite's parameters every epoch (a memory-mapped archive then stays on disk).
    """

    def __init__(
        self,
        archive_path: str,
        batch_size: int = 32,
        num_workers: int = 0,
        val_fraction: float = 0.1,
        split_seed: int = 0,
        trust_pickle: bool = False,
        nonfinite: Literal["raise", "drop"] = "raise",
        env: str | None = None,
        grid_dims: list[int] | None = None,
        labels_path: str | None = None,
        use_labels: bool = False,
        load_policies: bool = True,
        policy_hidden_sizes: list[int] | None = None,
        policy_activation: Literal["tanh", "relu"] | None = None,
        policy_final_activation: Literal["none", "tanh"] | None = None,
    ) -> None:
        super().__init__(
            archive_path, batch_size, num_workers, val_fraction, split_seed, trust_pickle, nonfinite, env,
            grid_dims, labels_path, policy_hidden_sizes=policy_hidden_sizes, policy_activation=policy_activation,
            policy_final_activation=policy_final_activation,
        )
        self.with_labels = use_labels
        self.with_policies = load_policies
        if use_labels and self.archive.labels is None:
            raise ArchiveError(
                f"{archive_path}: has no text labels; pass labels_path (make one with `pdiff archive label`)"
            )
