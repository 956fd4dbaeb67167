"""Open a trained checkpoint (VAE or latent diffusion model) without knowing its class in advance.

The evaluation and deployment commands take ``--checkpoint CKPT`` from either ``pdiff fit`` run. A checkpoint is
read with ``torch.load(weights_only=True)`` (no code from the file runs), its class is taken from the
hyperparameters LightningCLI records (``_class_path``) and must be one of this package's models, and every
weight is checked to be finite before the model is built.

The env a model was trained for (:meth:`LoadedModel.trained_env`) is the one its checkpoint records (the env of
the training archive, ``checkpoint["archive"]["env"]``). A checkpoint that predates that record falls back to the
env its training archive records, where that file is found and is a native archive, then to the env its data module
was given; when none of these is known, nothing is refused and the archive's env is used. The commands refuse an
archive or ``--env`` of another env (:func:`check_env`) unless told ``--allow-env-mismatch``.

The checkpoint-safety functions themselves live in :mod:`lightning_pdiff.models.checkpoints`, below both
LightningModules (which use them too); they are re-exported here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from lightning_pdiff.models.checkpoints import (
    REFITTED_BUFFERS,
    CheckpointError,
    check_checkpoint_finite,
    check_finite,
    read_checkpoint,
    restoring_from,
    state_mismatch,
)
from lightning_pdiff.models.ldm.lightning_module import LatentDiffusionModule
from lightning_pdiff.models.vae.lightning_module import VAEModule

if TYPE_CHECKING:
    from lightning_pdiff.archive import Archive

__all__ = [  # the checkpoint-safety names, re-exported for the imports that know them from here
    "REFITTED_BUFFERS",
    "CheckpointError",
    "EnvMismatchError",
    "LoadedModel",
    "MODEL_CLASSES",
    "check_checkpoint_finite",
    "check_conditions",
    "check_env",
    "check_finite",
    "load_generator",
    "load_model",
    "model_archive",
    "model_env",
    "read_checkpoint",
    "restoring_from",
    "state_mismatch",
    "training_archive_if_readable",
]

#: The classes a checkpoint may name; nothing else is ever imported from a checkpoint's hyperparameters.
MODEL_CLASSES: dict[str, type] = {
    "lightning_pdiff.models.vae.VAEModule": VAEModule,
    "lightning_pdiff.models.vae.lightning_module.VAEModule": VAEModule,
    "lightning_pdiff.models.ldm.LatentDiffusionModule": LatentDiffusionModule,
    "lightning_pdiff.models.ldm.lightning_module.LatentDiffusionModule": LatentDiffusionModule,
}


#: The option that makes the commands go on with an archive (or ``--env``) of another env than the model's.
ALLOW_ENV_MISMATCH = "--allow-env-mismatch"


class EnvMismatchError(ValueError):
    """An archive or ``--env`` of another env than the one a model was trained for (the message names both files
    and both envs)."""


@dataclasses.dataclass
class LoadedModel:
    """A model restored from a checkpoint, in eval mode on the requested device.

    Attributes:
        model: The :class:`VAEModule` or :class:`LatentDiffusionModule`.
        path: The checkpoint file.
        kind: ``"vae"`` or ``"ldm"``.
        archive_path: The archive the model was trained on, as its data module recorded it (``None`` if unknown);
            a relative path is relative to the folder training ran in.
        epoch: Training epoch the checkpoint was written at.
        archive_absolute: The same archive's absolute path, recorded beside it (``None`` in older checkpoints).
        env: The env the training archive records, recorded beside it (``None`` in older checkpoints).
        datamodule_env: The env the data module was given for files that do not record one (``None`` if none).
    """

    model: VAEModule | LatentDiffusionModule
    path: Path
    kind: str
    archive_path: str | None
    epoch: int | None
    archive_absolute: str | None = None
    env: str | None = None
    datamodule_env: str | None = None

    @property
    def conditioning(self) -> str | None:
        """``"measures"`` or ``"text"`` for a diffusion model, ``None`` for a VAE."""
        if isinstance(self.model, LatentDiffusionModule):
            return str(self.model.hparams.conditioning)
        return None

    def training_archive(self) -> str:
        """The recorded training archive, found from here: the path as recorded, else its recorded absolute path.

        Raises:
            CheckpointError: the checkpoint records no archive.
            FileNotFoundError: neither path exists; the message says that this is the checkpoint's recorded
                archive and that ``--archive`` overrides it.
        """
        if self.archive_path is None:
            raise CheckpointError(f"{self.path}: does not record its training archive (pass --archive PATH)")
        for candidate in (self.archive_path, self.archive_absolute):
            if candidate is not None and Path(candidate).exists():
                return candidate
        looked = []
        if not Path(self.archive_path).is_absolute():
            looked.append(f"not relative to {Path.cwd()} (a recorded relative path is relative to the folder "
                          "training ran in)")
        if self.archive_absolute is not None and self.archive_absolute != self.archive_path:
            looked.append(f"not at its recorded absolute path {self.archive_absolute}")
        raise FileNotFoundError(
            f"{self.archive_path}: the training archive recorded in {self.path} is not found"
            + (": " + ", ".join(looked) if looked else "")
            + " (pass --archive PATH to use a copy of it)"
        )

    def trained_env(self) -> tuple[str | None, str]:
        """``(env, how it is known)``: the env the model was trained for, as the checkpoint records it; for older
        checkpoints, as the training archive records it (a native file found from here, its header only), else the
        env the data module was given. ``(None, "")`` when none of these says."""
        from lightning_pdiff.archive import ArchiveError
        from lightning_pdiff.archive.native import is_native, recorded_env

        if self.env is not None:
            return self.env, "the env the checkpoint records"
        try:
            path = self.training_archive()
        except (CheckpointError, FileNotFoundError):
            path = None
        if path is not None and is_native(path):
            try:
                info = recorded_env(path)
            except (ArchiveError, OSError):
                info = None
            if info is not None:
                return info.name, f"the env its training archive {path} records"
        if self.datamodule_env is not None:
            return self.datamodule_env, "the env its data module was given"
        return None, ""


def _model_class(path: Path, hparams: dict[str, Any]) -> type:
    class_path = hparams.get("_class_path")
    if class_path is not None:
        if class_path not in MODEL_CLASSES:
            raise CheckpointError(f"{path}: holds a {class_path}, which is not a lightning_pdiff model")
        return MODEL_CLASSES[class_path]
    # Saved outside LightningCLI: tell the two apart by their arguments.
    return LatentDiffusionModule if "vae_checkpoint" in hparams else VAEModule


def _carried_encoder(state: Mapping[str, Any]) -> tuple[str, Any] | None:
    """``(key, extra state)`` of the text encoder a checkpoint carries, if any."""
    from lightning_pdiff.models.ldm.conditioners import CARRIED_ENCODER_FORMAT

    for key, value in state.items():
        if key.endswith("._extra_state") and isinstance(value, Mapping):
            if value.get("format") == CARRIED_ENCODER_FORMAT:
                return key, value
    return None


@contextlib.contextmanager
def _text_encoder_source(
    path: Path, state: Mapping[str, Any], text_encoder: str | Path | None
) -> Iterator[str | None]:
    """The folder a text model's encoder is rebuilt from (``None``: use the recorded name, local files only):
    ``text_encoder`` if given, else a temporary folder of the files and weights the checkpoint carries."""
    from lightning_pdiff.models.ldm.conditioners import carried_encoder_files, write_encoder_folder

    if text_encoder is not None:
        if not Path(text_encoder).is_dir():
            raise CheckpointError(f"{text_encoder}: no such text encoder folder (pass a folder written by "
                                  "save_pretrained, holding the encoder's config and tokenizer)")
        yield str(text_encoder)
        return
    carried = _carried_encoder(state)
    if carried is None:
        yield None  # the recorded name, looked up on this machine only
        return
    key, extra = carried
    try:
        files = carried_encoder_files(extra)
    except ValueError as e:
        raise CheckpointError(f"{path}: {e} (the file is damaged or was not written by lightning_pdiff)") from None
    prefix = key[: -len("_extra_state")] + "encoder."
    weights = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix) and torch.is_tensor(v)}
    with tempfile.TemporaryDirectory(prefix="pdiff_text_encoder_") as folder:
        write_encoder_folder(folder, files, weights)
        yield folder


def _build(path: Path, cls: type, kwargs: dict[str, Any], state: Mapping[str, Any]) -> VAEModule | LatentDiffusionModule:
    try:
        model = cls(**kwargs)
    except CheckpointError:
        raise
    except (TypeError, ValueError, KeyError) as e:
        reason = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"{path}: its hyperparameters do not build a {cls.__name__}: {reason}") from None
    problems = state_mismatch(model.state_dict(), state)
    if problems:
        raise CheckpointError(
            f"{path}: its weights do not fit the {cls.__name__} its hyperparameters describe: {problems} (the file "
            "was edited, or written by another version of lightning_pdiff)"
        )
    try:
        model.load_state_dict(state)
    except (RuntimeError, ValueError) as e:
        reason = " ".join(str(e).split())
        raise CheckpointError(f"{path}: does not load into {cls.__name__}: {reason}") from None
    return model


def load_model(path: str | Path, map_location: str | torch.device = "cpu",
               text_encoder: str | Path | None = None) -> LoadedModel:
    """Restore a VAE or LDM checkpoint written by ``pdiff fit`` (or any Lightning run of these classes).

    A diffusion model is self-contained: its VAE's hyperparameters and weights are inside it, so the VAE file it
    was trained from is not needed. A text model's checkpoint carries its encoder (config, tokenizer files and
    weights), which is rebuilt from it offline; no model hub is ever contacted, whatever the checkpoint names.
    Checkpoints written before the encoder travelled load the encoder named in their hyperparameters from a local
    folder or the Hugging Face cache only, or from ``text_encoder``.

    Args:
        path: The checkpoint.
        map_location: Device of the returned model.
        text_encoder: Folder (``save_pretrained``) to rebuild a text model's encoder from instead (config and
            tokenizer; the fine-tuned weights still come from the checkpoint).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a readable checkpoint, not one of this package's models, refused by
            ``weights_only`` loading, holding non-finite weights, weights that do not fit, or a text encoder that
            is not here.
    """
    from lightning_pdiff.models.ldm.conditioners import (
        DEFAULT_TEXT_ENCODER,
        TextEncoderUnavailableError,
        local_text_encoder,
    )

    path = Path(path)
    ckpt = read_checkpoint(path, map_location)
    hparams = dict(ckpt["hyper_parameters"])
    cls = _model_class(path, hparams)
    state = ckpt["state_dict"]
    check_finite(path, state)
    # A checkpoint that predates an argument gets the value it was trained with, not today's default.
    kwargs = cls.checkpoint_arguments(hparams)
    if cls is LatentDiffusionModule and kwargs.get("vae_hparams") is None:
        raise CheckpointError(f"{path}: this diffusion checkpoint does not record its VAE's hyperparameters")
    pretrained_text = kwargs.get("conditioning") == "text" and not kwargs.get("text_encoder_config")
    if cls is LatentDiffusionModule and pretrained_text:
        recorded = {k: kwargs[k] for k in ("text_encoder", "local_files_only") if k in kwargs}
        name = str(kwargs.get("text_encoder", DEFAULT_TEXT_ENCODER))
        try:
            with _text_encoder_source(path, state, text_encoder) as source:
                # Never the network: an untrusted checkpoint must not make this machine contact a hub, so a
                # recorded name is only looked up in local folders and the local cache.
                folder = source or local_text_encoder(name)
                if folder is None:
                    raise CheckpointError(
                        f"{path}: its text encoder {name!r} is not on this machine, and the checkpoint does not "
                        "carry it (written before checkpoints carried their encoder) (pass --text-encoder DIR, a "
                        "folder with that encoder's save_pretrained files, or put it in the Hugging Face cache)"
                    )
                model = _build(path, cls, {**kwargs, "text_encoder": folder, "local_files_only": True}, state)
        except TextEncoderUnavailableError as e:
            raise CheckpointError(f"{path}: its text encoder cannot be rebuilt: {e}") from None
        model.hparams.update(recorded)  # what it was trained with, not the temporary folder
    else:
        model = _build(path, cls, kwargs, state)
    model.to(map_location).eval()
    data = ckpt.get("datamodule_hyper_parameters") or {}
    archive = data.get("archive_path")
    record = ckpt.get("archive")
    absolute = None
    # The absolute path belongs to the relative one it was recorded beside.
    env = None
    if isinstance(record, Mapping) and archive is not None and record.get("path") == str(archive):
        absolute = record.get("absolute") if isinstance(record.get("absolute"), str) else None
        env = record.get("env") if isinstance(record.get("env"), str) else None
    given_env = data.get("env")
    return LoadedModel(
        model=model,
        path=path,
        kind="ldm" if cls is LatentDiffusionModule else "vae",
        archive_path=None if archive is None else str(archive),
        epoch=ckpt.get("epoch"),
        archive_absolute=absolute,
        env=env,
        datamodule_env=given_env if isinstance(given_env, str) else None,
    )


def load_generator(path: str | Path, map_location: str | torch.device = "cpu",
                   text_encoder: str | Path | None = None) -> LoadedModel:
    """:func:`load_model` for commands that generate policies for new conditions: a VAE is refused.

    Raises:
        ValueError: the checkpoint is a VAE's (it reconstructs given policies but cannot sample new ones).
    """
    loaded = load_model(path, map_location, text_encoder)
    if loaded.kind != "ldm":
        raise CheckpointError(
            f"{path}: is a {loaded.kind.upper()} checkpoint, which cannot sample policies on its own; "
            "pass a latent diffusion (LDM) checkpoint trained on top of it"
        )
    return loaded


# ------------------------------------------------------------------------------- the archive a model runs on
def model_archive(loaded: LoadedModel, path: str | None = None, check_policies: bool = True,
                  allow_env_mismatch: bool = False, **read_options: Any) -> tuple[str, Archive]:
    """``(path, archive)``: ``path``, else the archive the checkpoint was trained on
    (:meth:`LoadedModel.training_archive`), read with ``read_options`` (:func:`~lightning_pdiff.archive.load_archive`
    arguments).

    Args:
        loaded: The model.
        path: Another archive to use (``--archive``).
        check_policies: Refuse an archive whose policies are not the ones the model makes.
        allow_env_mismatch: Warn instead of refusing an archive of another env than the model's (:func:`check_env`).

    Raises:
        CheckpointError: ``path`` is not given and the checkpoint records no archive.
        FileNotFoundError: the recorded archive is not found.
        ArchiveError: the archive cannot be read.
        EnvMismatchError: the archive records another env than the model was trained for.
        ValueError: other policies than the model's.
    """
    from lightning_pdiff.archive import load_archive

    path = path or loaded.training_archive()
    archive = load_archive(path, **read_options)
    spec = loaded.model.policy_spec
    if check_policies and spec != archive.spec:
        raise ValueError(
            f"{path}: its policies ({archive.spec.describe()}) differ from the model's ({spec.describe()}) in "
            f"{loaded.path}"
        )
    if archive.env is not None:  # after the policies: a misfit cannot be forced, another env can
        check_env(loaded, archive.env.name, path, allow_env_mismatch)
    return path, archive


def training_archive_if_readable(loaded: LoadedModel) -> tuple[Archive | None, str]:
    """:func:`model_archive` for commands that can do without it: the training archive, or ``None`` with the
    reason it cannot be had."""
    from lightning_pdiff.archive import ArchiveError

    if loaded.archive_path is None:
        return None, "the checkpoint does not record its training archive"
    try:
        path = loaded.training_archive()
    except FileNotFoundError:
        return None, f"its training archive {loaded.archive_path} is not found"
    try:
        return model_archive(loaded, path, check_policies=False)[1], ""
    except (ArchiveError, OSError) as e:
        return None, f"its training archive cannot be read: {e}"


def check_env(loaded: LoadedModel, env: str, source: str, allow_mismatch: bool = False) -> None:
    """Refuse to run ``loaded`` in ``env`` when it was trained for another env (:meth:`LoadedModel.trained_env`);
    nothing is refused when that env is not known (a checkpoint that records none, whose training archive is gone).

    Args:
        loaded: The model.
        env: The env it would run in.
        source: Where ``env`` comes from, for the message: an archive file, or ``"--env"``.
        allow_mismatch: Go on with a warning on stderr instead (``--allow-env-mismatch``).

    Raises:
        EnvMismatchError: one line naming the archive (or ``--env``), the checkpoint and both envs.
    """
    trained, how = loaded.trained_env()
    if trained is None or env == trained:
        return
    if source == "--env":
        problem = f"--env {env}: the checkpoint {loaded.path} was trained on {trained} ({how}"
        fix = f"pass --env {trained} or leave --env out"
    else:
        problem = f"{source}: records env {env}, but the checkpoint {loaded.path} was trained on {trained} ({how}"
        fix = f"pass an archive of {trained}"
    if not allow_mismatch:
        raise EnvMismatchError(f"{problem}; {fix}, or {ALLOW_ENV_MISMATCH} to run its policies in {env} anyway)")
    print(f"pdiff: warning: {problem}); going on in {env} because of {ALLOW_ENV_MISMATCH}: the model's policies were "
          f"made for {trained}, so what they do in {env} says little about the model", file=sys.stderr)


def check_conditions(loaded: LoadedModel, archive: Archive, where: str) -> None:
    """Refuse an archive whose elites a diffusion model cannot be conditioned on: no labels for a text model,
    another number of measures for a measure model (``where`` names the archive in the message)."""
    if loaded.conditioning == "text" and archive.labels is None:
        raise ValueError(f"{where}: has no labels for the text model {loaded.path}; pass --labels")
    if loaded.conditioning == "measures" and archive.measure_dim != loaded.model.hparams.measure_dim:
        raise ValueError(f"{where}: has {archive.measure_dim} measures, the model {loaded.path} "
                         f"{loaded.model.hparams.measure_dim}")


def model_env(loaded: LoadedModel, archive: Archive | None, why_no_archive: str = "", name: str | None = None,
              backend: str | None = None, episode_length: int | None = None,
              allow_env_mismatch: bool = False) -> dict[str, Any]:
    """The env a model's policies run in, ``{"name", "backend", "episode_length"}``: the arguments where given,
    else what the training ``archive`` records (``None``: not available, for the reason ``why_no_archive``).

    Raises:
        EnvMismatchError: ``name``, or the env the training archive records, is not the one the model was trained
            for (:func:`check_env`; with ``allow_env_mismatch`` a warning instead).
        ValueError: no env given or recorded, an unknown env, or one the model's policies do not fit, or an
            ``episode_length`` that is not positive.
    """
    from lightning_pdiff.envs import ENV_SPECS
    from lightning_pdiff.envs.locomotion import BRAX_V1

    recorded = archive.env if archive is not None else None
    name = name or (recorded.name if recorded else None)
    if name is None:
        reason = why_no_archive or f"its training archive {loaded.archive_path} does not record one"
        raise ValueError(f"{loaded.path}: the env is unknown ({reason}): pass --env (one of {sorted(ENV_SPECS)})")
    if name not in ENV_SPECS:
        raise ValueError(f"unknown env {name!r}; known: {sorted(ENV_SPECS)}")
    if episode_length is not None and episode_length <= 0:
        raise ValueError(f"--episode-length: {episode_length} is not a positive number of steps (leave it out to use "
                         "the training archive's)")
    backend = backend or (recorded.backend if recorded else "spring")
    if episode_length is None:
        episode_length = recorded.episode_length if recorded else 1000
    spec = loaded.model.policy_spec
    env_spec = ENV_SPECS[name]
    # ENV_SPECS hold current Brax's sizes; Brax v1 (PPGA archives) had other observations, so no check there.
    if backend != BRAX_V1 and (spec.obs_dim, spec.action_dim) != (env_spec.obs_dim, env_spec.action_dim):
        raise ValueError(f"{loaded.path}: generates {spec.describe()}, which does not fit {name} "
                         f"(obs={env_spec.obs_dim}, act={env_spec.action_dim})")
    given = archive is None or archive.env is None or name != archive.env.name
    check_env(loaded, name, "--env" if given else str(archive.source), allow_env_mismatch)
    return {"name": name, "backend": backend, "episode_length": int(episode_length)}
