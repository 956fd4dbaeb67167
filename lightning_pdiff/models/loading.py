"""Open a trained checkpoint (VAE or latent diffusion model) without knowing its class in advance.

The evaluation and deployment commands take ``--checkpoint CKPT`` from either ``pdiff fit`` run. A checkpoint is
read with ``torch.load(weights_only=True)`` (no code from the file runs), its class is taken from the
hyperparameters LightningCLI records (``_class_path``) and must be one of this package's models, and every
weight is checked to be finite before the model is built.
"""

from __future__ import annotations

import dataclasses
import inspect
import pickle
from pathlib import Path
from typing import Any

import torch

from lightning_pdiff.models.ldm.lightning_module import LatentDiffusionModule
from lightning_pdiff.models.vae.lightning_module import VAEModule

#: The classes a checkpoint may name; nothing else is ever imported from a checkpoint's hyperparameters.
MODEL_CLASSES: dict[str, type] = {
    "lightning_pdiff.models.vae.VAEModule": VAEModule,
    "lightning_pdiff.models.vae.lightning_module.VAEModule": VAEModule,
    "lightning_pdiff.models.ldm.LatentDiffusionModule": LatentDiffusionModule,
    "lightning_pdiff.models.ldm.lightning_module.LatentDiffusionModule": LatentDiffusionModule,
}


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


@dataclasses.dataclass
class LoadedModel:
    """A model restored from a checkpoint, in eval mode on the requested device.

    Attributes:
        model: The :class:`VAEModule` or :class:`LatentDiffusionModule`.
        path: The checkpoint file.
        kind: ``"vae"`` or ``"ldm"``.
        archive_path: The archive the model was trained on, as its data module recorded it (``None`` if unknown).
        epoch: Training epoch the checkpoint was written at.
    """

    model: VAEModule | LatentDiffusionModule
    path: Path
    kind: str
    archive_path: str | None
    epoch: int | None

    @property
    def conditioning(self) -> str | None:
        """``"measures"`` or ``"text"`` for a diffusion model, ``None`` for a VAE."""
        if isinstance(self.model, LatentDiffusionModule):
            return str(self.model.hparams.conditioning)
        return None


def _read(path: Path, map_location: str | torch.device) -> dict[str, Any]:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    if path.is_dir():
        raise CheckpointError(f"{path}: is a directory, not a checkpoint file (look in its checkpoints/ folder)")
    with open(path, "rb") as f:
        magic = f.read(4)
    # torch.save writes a zip archive (or, in old versions, a pickle, which starts with the PROTO opcode).
    if magic[:4] != b"PK\x03\x04" and magic[:1] != b"\x80":
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint (neither a zip archive nor a pickle)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(
            f"{path}: holds objects other than tensors and plain values; it was not unpickled, since loading it "
            "could run code from the file. Checkpoints written by pdiff fit never do"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint (truncated or corrupt?): {e}") from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "hyper_parameters" not in ckpt:
        raise CheckpointError(f"{path}: not a Lightning checkpoint of a lightning_pdiff model (no state_dict/hparams)")
    return ckpt


def _model_class(path: Path, hparams: dict[str, Any]) -> type:
    class_path = hparams.get("_class_path")
    if class_path is not None:
        if class_path not in MODEL_CLASSES:
            raise CheckpointError(f"{path}: holds a {class_path}, which is not a lightning_pdiff model")
        return MODEL_CLASSES[class_path]
    # Saved outside LightningCLI: tell the two apart by their arguments.
    return LatentDiffusionModule if "vae_checkpoint" in hparams else VAEModule


def _check_finite(path: Path, state_dict: dict[str, torch.Tensor]) -> None:
    for name, value in state_dict.items():
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            if name == "latent_scale":
                raise CheckpointError(f"{path}: the latent scale was never fitted (the model was not trained)")
            bad = int((~torch.isfinite(value)).sum())
            raise CheckpointError(f"{path}: weight {name} has {bad} non-finite values (NaN/Inf); training diverged")


def load_model(path: str | Path, map_location: str | torch.device = "cpu") -> LoadedModel:
    """Restore a VAE or LDM checkpoint written by ``pdiff fit`` (or any Lightning run of these classes).

    A diffusion model is self-contained: its VAE's hyperparameters and weights are inside it, so the VAE file it
    was trained from is not needed.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a readable checkpoint, not one of this package's models, refused by
            ``weights_only`` loading, or holding non-finite weights.
    """
    path = Path(path)
    ckpt = _read(path, map_location)
    hparams = dict(ckpt["hyper_parameters"])
    cls = _model_class(path, hparams)
    state = ckpt["state_dict"]
    _check_finite(path, state)
    accepted = inspect.signature(cls.__init__).parameters
    kwargs = {k: v for k, v in hparams.items() if k in accepted and k != "self"}
    if cls is LatentDiffusionModule and kwargs.get("vae_hparams") is None:
        raise CheckpointError(f"{path}: this diffusion checkpoint does not record its VAE's hyperparameters")
    try:
        model = cls(**kwargs)
        model.load_state_dict(state)
    except (TypeError, RuntimeError) as e:
        raise CheckpointError(f"{path}: does not match {cls.__name__}: {str(e).splitlines()[0]}") from None
    model.to(map_location).eval()
    data = ckpt.get("datamodule_hyper_parameters") or {}
    archive = data.get("archive_path")
    return LoadedModel(
        model=model,
        path=path,
        kind="ldm" if cls is LatentDiffusionModule else "vae",
        archive_path=None if archive is None else str(archive),
        epoch=ckpt.get("epoch"),
    )


def load_generator(path: str | Path, map_location: str | torch.device = "cpu") -> LoadedModel:
    """:func:`load_model` for commands that generate policies for new conditions: a VAE is refused.

    Raises:
        ValueError: the checkpoint is a VAE's (it reconstructs given policies but cannot sample new ones).
    """
    loaded = load_model(path, map_location)
    if loaded.kind != "ldm":
        raise CheckpointError(
            f"{path}: is a {loaded.kind.upper()} checkpoint, which cannot sample policies on its own; "
            "pass a latent diffusion (LDM) checkpoint trained on top of it"
        )
    return loaded
