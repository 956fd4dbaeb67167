"""Checkpoint safety, below the models that use it: read a checkpoint without running code from it, refuse NaN/Inf
weights and optimizer states, and say what keeps a state dict from fitting a model.

The LightningModules check every checkpoint they are restored from with these (``on_load_checkpoint``), and
:mod:`lightning_pdiff.models.loading`, which builds either module from a file, uses them too; so this module imports
neither module.
"""

from __future__ import annotations

import pickle
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from lightning.pytorch import LightningModule


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu", what: str = "checkpoint",
                    lightning_model: bool = True) -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)``: no code from the file ever runs.

    Args:
        path: The file.
        map_location: Where tensors go.
        what: How messages call the file (``"checkpoint"``, ``"VAE checkpoint"``, ...).
        lightning_model: Also require a Lightning checkpoint of a model (``state_dict`` and hyperparameters).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: a directory, not a PyTorch checkpoint, truncated, or holding objects other than tensors
            and plain values (refused, not unpickled).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such {what}")
    if path.is_dir():
        raise CheckpointError(f"{path}: is a directory, not a {what} file (look in its checkpoints/ folder)")
    with open(path, "rb") as f:
        magic = f.read(4)
    # torch.save writes a zip archive (or, in old versions, a pickle, which starts with the PROTO opcode).
    if magic[:4] != b"PK\x03\x04" and magic[:1] != b"\x80":
        raise CheckpointError(f"{path}: not a readable PyTorch {what} (neither a zip archive nor a pickle)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(
            f"{path}: holds objects other than tensors and plain values; it was not unpickled, since loading it "
            "could run code from the file (checkpoints written by pdiff fit never do)"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        reason = (str(e).strip().splitlines() or [type(e).__name__])[0].split(". ")[0].rstrip(".")
        raise CheckpointError(f"{path}: not a readable PyTorch {what} (truncated or corrupt?): {reason}") from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{path}: not a Lightning checkpoint (no state_dict)")
    if lightning_model and "hyper_parameters" not in ckpt:
        raise CheckpointError(f"{path}: not a Lightning checkpoint of a lightning_pdiff model (no state_dict/hparams)")
    return ckpt


def restoring_from(module: LightningModule) -> str:
    """The checkpoint file a LightningModule is being restored from, for messages (``trainer.ckpt_path``)."""
    try:
        path = module.trainer.ckpt_path
    except RuntimeError:  # not attached to a trainer: load_from_checkpoint
        path = None
    return str(path) if path else "checkpoint"


#: Buffers that are NaN until fitted; a training run refits them, so resuming from such a checkpoint is fine.
REFITTED_BUFFERS = ("latent_scale",)


def check_finite(where: str | Path, state_dict: Mapping[str, Any], unfitted_ok: Collection[str] = ()) -> None:
    """Refuse a state dict with a NaN/Inf tensor, naming it.

    Args:
        where: The file, for the message.
        state_dict: ``{name: tensor}`` (other values are skipped).
        unfitted_ok: Names whose NaN means "not fitted yet" and is accepted (e.g. when training will refit them).

    Raises:
        CheckpointError: the first non-finite tensor, by name.
    """
    for name, value in state_dict.items():
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            if name in REFITTED_BUFFERS:
                if name in unfitted_ok and bool(torch.isnan(value).all()):
                    continue
                raise CheckpointError(f"{where}: the latent scale was never fitted (the model was not trained)")
            bad = int((~torch.isfinite(value)).sum())
            raise CheckpointError(
                f"{where}: weight {name} has {bad} non-finite values (NaN/Inf); training diverged or the file is "
                "damaged (use an earlier checkpoint)"
            )


def check_checkpoint_finite(where: str | Path, checkpoint: Mapping[str, Any],
                            unfitted_ok: Collection[str] = ()) -> None:
    """:func:`check_finite` on a checkpoint's weights and on its optimizer states (a NaN Adam moment spreads to
    every weight at the next step of a resumed run).

    Raises:
        CheckpointError: naming the first non-finite tensor.
    """
    check_finite(where, checkpoint.get("state_dict") or {}, unfitted_ok)
    for i, optimizer in enumerate(checkpoint.get("optimizer_states") or []):
        states = optimizer.get("state", {}) if isinstance(optimizer, Mapping) else {}
        for param, moments in states.items():
            for key, value in (moments.items() if isinstance(moments, Mapping) else ()):
                if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
                    bad = int((~torch.isfinite(value)).sum())
                    raise CheckpointError(
                        f"{where}: optimizer state {key} of parameter {param} (optimizer {i}) has {bad} non-finite "
                        "values (NaN/Inf); training diverged or the file is damaged (use an earlier checkpoint)"
                    )


def _names(names: list[str], limit: int = 3) -> str:
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def state_mismatch(expected: Mapping[str, Any], found: Mapping[str, Any]) -> str:
    """What keeps ``found`` (a checkpoint's state dict) from loading into a model whose state is ``expected``:
    missing and unexpected tensors and shape differences, by name, on one line; empty when it fits."""
    def tensors(d: Mapping[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in d.items() if not k.endswith("._extra_state") and k != "_extra_state"}

    want, got = tensors(expected), tensors(found)
    missing = sorted(set(want) - set(got))
    unexpected = sorted(set(got) - set(want))
    shapes = [
        f"{k} is {tuple(got[k].shape)} in the file but {tuple(want[k].shape)} in the model"
        for k in sorted(set(want) & set(got))
        if torch.is_tensor(got[k]) and torch.is_tensor(want[k]) and got[k].shape != want[k].shape
    ]
    parts = []
    if missing:
        parts.append(f"missing {len(missing)} tensor(s): {_names(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected tensor(s): {_names(unexpected)}")
    if shapes:
        parts.append("; ".join(shapes[:3]) + (f"; and {len(shapes) - 3} more shapes differ" if len(shapes) > 3 else ""))
    return "; ".join(parts)
