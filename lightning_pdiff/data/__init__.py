"""LightningDataModules over archive files."""

from lightning_pdiff.data.datamodules import (
    ArchiveDataModule,
    ArchiveDataset,
    LatentDataModule,
    ParamStats,
    PolicyDataModule,
    elite_batch,
    load_labels_json,
    save_labels_json,
)

__all__ = [
    "ArchiveDataModule",
    "ArchiveDataset",
    "LatentDataModule",
    "ParamStats",
    "PolicyDataModule",
    "elite_batch",
    "load_labels_json",
    "save_labels_json",
]
