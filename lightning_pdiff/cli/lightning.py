"""LightningCLI in subclass mode: ``pdiff fit --config conf/<env>/vae.yaml``.

Any LightningModule / LightningDataModule class path is accepted. The data module's facts (policy spec,
measure dim) are linked into the model at instantiation, so a config never repeats what the archive already
says; a model that has no such argument simply does not receive it (nor records it in its checkpoint).

Every fit gets the same callbacks, configured under top-level keys (LightningCLI's "forced callbacks"; their
defaults are :data:`CALLBACK_DEFAULTS`):

- ``rollout``: :class:`lightning_pdiff.callbacks.RolloutEvaluation` (the CVT subset rolled out every
  ``rollout.every_n_epochs`` epochs);
- ``checkpoint``: the best epoch by a rollout metric (``checkpoint.monitor`` / ``checkpoint.mode``);
- ``last_checkpoint``: the latest epoch, also as ``last.ckpt`` (``--ckpt_path last`` resumes from it), and the
  final one when training ends between two rollouts (:class:`LatestCheckpoint`).

Validation runs, and both checkpoints are written, at the rollout cadence (the rollouts run at the end of a
validation, and the monitored metrics exist only then); validation every epoch was a quarter of the 1000-step
recipe's training time, since with ``val_fraction: 0`` it is a pass over the whole archive. The checkpoints go
into ``<trainer.default_root_dir>/checkpoints``, and the TensorBoard logs to ``<trainer.default_root_dir>/version_N``
(training losses every ``log_every_n_steps`` steps): a config names its run folder once
(``trainer.default_root_dir``) and the rollout cadence once (``rollout.every_n_epochs``). These derived values
are links, which ``--print_config`` does not print (jsonargparse omits link targets) and which cannot be set
on their own. ``trainer.callbacks`` (default: a LearningRateMonitor) holds anything else.

With stdout not a terminal (a log file, a batch job), the progress bar is replaced by plain lines
(:class:`lightning_pdiff.cli.progress.PlainProgress`); ``PDIFF_PROGRESS=bar`` keeps the bar anyway.

Checkpoints are written atomically (:class:`AtomicCheckpointIO`, unless ``trainer.plugins`` or the strategy names
another CheckpointIO): a full disk or a crash mid-save leaves the previous ``last.ckpt`` whole.

Configs use omegaconf interpolation (``${...}``) within a file; the resolved config is saved in the log folder
as ``config.yaml``.
"""

from __future__ import annotations

import inspect
import logging
import os
import warnings
from collections.abc import Sequence
from typing import Any

import lightning as L
import torch
from lightning.fabric.plugins import CheckpointIO, TorchCheckpointIO
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, ProgressBar
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.strategies import Strategy

from lightning_pdiff.callbacks import RolloutEvaluation
from lightning_pdiff.cli.interrupt_fit import FitInterruptNote
from lightning_pdiff.cli.progress import PlainProgress, wants_plain_progress

#: ``model.init_args.<name>`` receives ``compute(datamodule)`` at instantiation.
DATA_LINKS = {
    "obs_dim": lambda dm: dm.policy_spec.obs_dim,
    "action_dim": lambda dm: dm.policy_spec.action_dim,
    "hidden_sizes": lambda dm: tuple(dm.policy_spec.hidden_sizes),
    "activation": lambda dm: dm.policy_spec.activation,
    "has_logstd": lambda dm: dm.policy_spec.has_logstd,
    "measure_dim": lambda dm: dm.measure_dim,
}

class LatestCheckpoint(ModelCheckpoint):
    """The ``last_checkpoint`` callback: a ModelCheckpoint of the latest epoch that also saves when training ends
    between two of its epochs. Saves follow the rollout cadence, so ``--trainer.max_epochs 260`` at a cadence of 50
    would otherwise leave ``last.ckpt`` at epoch 250 and drop the last 10 epochs from the chain that reads it (a
    plain ModelCheckpoint saves at the end of training only if it has never saved)."""

    @property
    def state_key(self) -> str:
        # A plain ModelCheckpoint's key for the same settings: checkpoints written before this class still resume.
        return "ModelCheckpoint" + super().state_key[len(type(self).__qualname__):]

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._should_skip_saving_checkpoint(trainer):  # skips a step already saved, and non-fit runs
            candidates = self._monitor_candidates(trainer)
            # Past the final epoch the trainer's counter has moved on: name the file after the epoch trained last,
            # as every other save does.
            candidates["epoch"] = torch.tensor(max(trainer.current_epoch - 1, 0))
            self._save_topk_checkpoint(trainer, candidates)
            self._save_last_checkpoint(trainer, candidates)
        super().on_train_end(trainer, pl_module)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint IO, saving a local checkpoint through
    :func:`~lightning_pdiff.archive.files.atomic_writer`: to a temporary file next to it, renamed over it when
    complete. (Lightning's own save stages the file in the system temporary folder and moves it; across file
    systems that move copies into the destination, so a full disk truncates the earlier ``last.ckpt``.) Remote
    paths and ``storage_options`` go to Lightning's implementation."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        from fsspec.utils import get_protocol

        if storage_options is not None or get_protocol(str(path)) != "file":
            return super().save_checkpoint(checkpoint, path, storage_options)
        import io

        from lightning_pdiff.archive.files import write_atomic

        # Serialised in memory first, as Lightning does: torch's zip writer turns a failed write into a RuntimeError
        # that hides the OSError (a full disk) this should report.
        buffer = io.BytesIO()
        torch.save(checkpoint, buffer)
        write_atomic(path, buffer.getbuffer())
        return None


#: The forced callbacks: key -> (class, defaults). A config (or ``--rollout.num_episodes 50``) overrides any of them.
CALLBACK_DEFAULTS: dict[str, tuple[type, dict[str, Any]]] = {
    "rollout": (RolloutEvaluation, {"every_n_epochs": 50, "n_regions": 50, "num_episodes": 10}),
    "checkpoint": (ModelCheckpoint, {
        "monitor": "rollout/mean_error_in_measure", "mode": "min", "save_top_k": 1, "save_last": False,
        "auto_insert_metric_name": False, "filename": "epoch{epoch:04d}-mem{rollout/mean_error_in_measure:.3f}",
    }),
    # No monitor: keeps the most recent epoch. Lightning writes a callback's last.ckpt only when that callback saves,
    # so the monitored one above would make last.ckpt its best epoch.
    "last_checkpoint": (LatestCheckpoint, {
        "monitor": None, "save_top_k": 1, "save_last": True, "auto_insert_metric_name": False,
        "filename": "latest-epoch{epoch:04d}",
    }),
}

#: Trainer defaults of every fit (the configs and ``conf/trainer/*.yaml`` override them).
TRAINER_DEFAULTS: dict[str, Any] = {
    "log_every_n_steps": 10,
    "logger": {"class_path": "lightning.pytorch.loggers.TensorBoardLogger"},
    "callbacks": [{"class_path": "lightning.pytorch.callbacks.LearningRateMonitor",
                   "init_args": {"logging_interval": "step"}}],
}

#: ``--ckpt_path`` values Lightning resolves itself (not a file to check).
SPECIAL_CKPT_PATHS = ("last", "best", "hpc", "registry")


def checkpoint_dir(root: str | None) -> str:
    """``<run folder>/checkpoints`` (``checkpoints`` in the working directory without one, as Lightning does)."""
    return os.path.join(root, "checkpoints") if root else "checkpoints"


def log_parent(root: str | None) -> str:
    """The logger's ``save_dir``: the run folder's parent, so that logs land in ``<run folder>/version_N``."""
    return (os.path.dirname(os.path.normpath(root)) or ".") if root else "."


def log_name(root: str | None) -> str:
    """The logger's ``name``: the run folder's own name (Lightning's ``lightning_logs`` without one)."""
    return os.path.basename(os.path.normpath(root)) if root else "lightning_logs"


class PdiffCLI(LightningCLI):
    """LightningCLI with the data -> model links and the shared callbacks of this project, and a ``--ckpt_path``
    file checked before anything is built (readable with ``weights_only``, no NaN/Inf weights or optimizer states)
    and then restored with ``weights_only=True`` (``--weights_only`` of every subcommand defaults to true)."""

    def setup_parser(
        self, add_subcommands: bool, main_kwargs: dict[str, Any], subparser_kwargs: dict[str, Any]
    ) -> None:
        super().setup_parser(add_subcommands, main_kwargs, subparser_kwargs)
        if add_subcommands:
            # Lightning leaves `weights_only` to torch.load, whose default is False before torch 2.6 (with a
            # FutureWarning) and anywhere TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD is set: a resume would run whatever code a
            # checkpoint file holds. Ours hold only tensors, numbers, strings and containers of them (the model's
            # and optimizer's states, the loops', the callbacks', the hyperparameters), which weights_only reads.
            self.parser.set_defaults({f"{name}.weights_only": True for name in self.subcommands()})

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        for name, compute in DATA_LINKS.items():
            parser.link_arguments("data", f"model.init_args.{name}", compute_fn=compute, apply_on="instantiate")
        defaults: dict[str, Any] = {f"trainer.{k}": v for k, v in TRAINER_DEFAULTS.items()}
        for key, (cls, values) in CALLBACK_DEFAULTS.items():
            parser.add_lightning_class_args(cls, key)
            defaults.update({f"{key}.{k}": v for k, v in values.items()})
        parser.set_defaults(defaults)
        parser.link_arguments("rollout.every_n_epochs", "trainer.check_val_every_n_epoch")
        for key in ("checkpoint", "last_checkpoint"):
            parser.link_arguments("rollout.every_n_epochs", f"{key}.every_n_epochs")
            parser.link_arguments("trainer.default_root_dir", f"{key}.dirpath", compute_fn=checkpoint_dir)
        parser.link_arguments("trainer.default_root_dir", "trainer.logger.init_args.save_dir", compute_fn=log_parent)
        parser.link_arguments("trainer.default_root_dir", "trainer.logger.init_args.name", compute_fn=log_name)

    def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
        super().parse_arguments(parser, args)
        subcommand = self.config.get("subcommand")
        ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if ckpt_path and str(ckpt_path) not in SPECIAL_CKPT_PATHS and not str(ckpt_path).startswith(
                ("registry:", "hpc:", "http://", "https://")):
            from lightning_pdiff.models.loading import REFITTED_BUFFERS, check_checkpoint_finite, read_checkpoint

            # Lightning would otherwise read it with a bare torch.load (a traceback for a damaged file) and
            # resume from NaN weights without a word.
            check_checkpoint_finite(ckpt_path, read_checkpoint(ckpt_path, lightning_model=False),
                                    unfitted_ok=REFITTED_BUFFERS)

    def before_instantiate_classes(self) -> None:
        # `trainer.enable_checkpointing: false` means no checkpoints, also not the shared ones: Lightning refuses
        # that flag next to a ModelCheckpoint, so the trainer is built with it and the checkpoints are dropped after.
        trainer = self._trainer_config()
        self._checkpointing = trainer.get("enable_checkpointing") is not False
        if not self._checkpointing:
            trainer["enable_checkpointing"] = True

    def after_instantiate_classes(self) -> None:
        # Lightning records every applied data -> model link in the model's hyperparameters, also one the class has
        # no argument for; `--ckpt_path FILE` would then feed e.g. measure_dim back to a VAEModule. `hparams` is the
        # mutable set that checkpoints store.
        accepted = inspect.signature(type(self.model).__init__).parameters
        foreign = [name for name in DATA_LINKS if name not in accepted and name in self.model.hparams]
        for name in foreign:
            self.model.hparams.pop(name)
        if foreign:
            # The logger writes `hparams_initial` (TensorBoard's hparams.yaml), a frozen copy Lightning took inside
            # save_hyperparameters before this point: take it again from what is left.
            self.model.save_hyperparameters(dict(self.model.hparams))
        if not self._checkpointing:
            self._trainer_config()["enable_checkpointing"] = False  # as given, in the saved config.yaml
            self.trainer.callbacks = [cb for cb in self.trainer.callbacks if not isinstance(cb, ModelCheckpoint)]
        if wants_plain_progress() and os.environ.get("PDIFF_PROGRESS") != "bar":
            self.trainer.callbacks = [cb for cb in self.trainer.callbacks if not isinstance(cb, ProgressBar)]
            self.trainer.callbacks.append(PlainProgress())
        if not self.trainer.loggers:  # `trainer.logger: false`: nothing to monitor the learning rate into
            self.trainer.callbacks = [cb for cb in self.trainer.callbacks if not isinstance(cb, LearningRateMonitor)]
        # What Ctrl-C keeps: `pdiff: interrupted: kept the checkpoint .../last.ckpt (epoch N); ... --ckpt_path last`.
        self.trainer.callbacks.append(FitInterruptNote())

    def instantiate_trainer(self, **kwargs: Any) -> L.Trainer:
        # The atomic checkpoint IO joins the trainer's plugins unless a plugin or the strategy brings its own.
        config = {**self._get(self.config_init, "trainer", default={}), **kwargs}
        plugins = config.get("plugins")
        plugins = [] if plugins is None else list(plugins) if isinstance(plugins, (list, tuple)) else [plugins]
        strategy = config.get("strategy")
        own = any(isinstance(p, CheckpointIO) for p in plugins) or (
            isinstance(strategy, Strategy) and getattr(strategy, "_checkpoint_io", None) is not None)
        if not own:
            kwargs["plugins"] = [*plugins, AtomicCheckpointIO()]
        return super().instantiate_trainer(**kwargs)

    def _trainer_config(self) -> Any:
        return self.config[self.subcommand].trainer if self.subcommand else self.config.trainer


def build_cli(args: Sequence[str] | None = None, run: bool = True, exit_on_error: bool = True,
              callbacks: Sequence[L.Callback] = ()) -> LightningCLI:
    """Build (and by default run) the training CLI.

    Args:
        args: Command line (``None``: ``sys.argv``).
        run: Run the subcommand.
        exit_on_error: Print jsonargparse's usage and error and exit on a parse error (as LightningCLI does);
            False raises ``argparse.ArgumentError`` instead (``pdiff`` prints it on one line).
        callbacks: Callbacks the trainer gets besides the config's (not part of the config: ``pdiff distill``'s
            progress lines).
    """
    # Lightning's own use of torch's deprecated `LeafSpec` (torch 2.13) warns on every fit: not ours to act on, so
    # silenced at that one source module and nowhere else.
    warnings.filterwarnings("ignore", message=r".*LeafSpec.*is deprecated", category=FutureWarning,
                            module=r"lightning\.pytorch\.utilities\._pytree")
    if not exit_on_error:
        # "Seed set to N" would come before a one-line error; the seed is in the run's config.yaml anyway.
        logging.getLogger("lightning.fabric.utilities.seed").setLevel(logging.WARNING)
    return PdiffCLI(
        L.LightningModule,
        L.LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        save_config_kwargs={"overwrite": True},
        parser_kwargs={"parser_mode": "omegaconf", "exit_on_error": exit_on_error},
        args=list(args) if args is not None else None,
        run=run,
        trainer_defaults={"callbacks": list(callbacks)} if callbacks else None,
    )
