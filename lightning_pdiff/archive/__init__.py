"""Archives of policies: the policy layout, the in-memory archive, file formats and CVT subsets."""

from lightning_pdiff.archive.archive import (
    DEFAULT_GRID_DIMS,
    QD_OFFSETS_PER_STEP,
    Archive,
    ArchiveError,
    EnvInfo,
    GridSpec,
)
from lightning_pdiff.archive.cvt import cvt_centroids, cvt_subset
from lightning_pdiff.archive.files import WriteError
from lightning_pdiff.archive.formats import UntrustedPickleError, load_archive
from lightning_pdiff.archive.native import load_archive_native, save_archive
from lightning_pdiff.archive.spec import OBS_NORM_EPS, PolicySpec, normalize_obs

__all__ = [
    "DEFAULT_GRID_DIMS",
    "OBS_NORM_EPS",
    "QD_OFFSETS_PER_STEP",
    "Archive",
    "ArchiveError",
    "EnvInfo",
    "GridSpec",
    "PolicySpec",
    "UntrustedPickleError",
    "WriteError",
    "cvt_centroids",
    "cvt_subset",
    "load_archive",
    "load_archive_native",
    "normalize_obs",
    "save_archive",
]
