"""LightningCLI in subclass mode: ``pdiff fit --config conf/<env>/vae.yaml``.

Any LightningModule / LightningDataModule class path is accepted. The data module's facts (policy spec,
measure dim) are linked into the model at instantiation, so a config never repeats what the archive already
says; a model that has no such argument simply does not receive it. Configs use omegaconf interpolation
(``${...}``) within a file; the resolved config is saved in the log folder as ``config.yaml``.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Sequence
from typing import Any

import lightning as L
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, _get_module_type, _InstantiatorFn

#: ``model.init_args.<name>`` receives ``compute(datamodule)`` at instantiation.
DATA_LINKS = {
    "obs_dim": lambda dm: dm.policy_spec.obs_dim,
    "action_dim": lambda dm: dm.policy_spec.action_dim,
    "hidden_sizes": lambda dm: tuple(dm.policy_spec.hidden_sizes),
    "activation": lambda dm: dm.policy_spec.activation,
    "has_logstd": lambda dm: dm.policy_spec.has_logstd,
    "measure_dim": lambda dm: dm.measure_dim,
}


class _AcceptedLinksInstantiator(_InstantiatorFn):
    """Lightning's instantiator, but a link the model class has no argument for is not recorded in its
    hyperparameters (Lightning records every applied link, and ``--ckpt_path FILE`` would then feed e.g.
    ``measure_dim`` back to a VAEModule that does not take it)."""

    def __call__(self, class_type: type, *args: Any, applied_instantiation_links: dict, **kwargs: Any) -> Any:
        params = inspect.signature(class_type.__init__).parameters
        prefix = f"{self.key}.init_args."
        kept = {
            k: v for k, v in applied_instantiation_links.items() if not k.startswith(prefix) or k[len(prefix):] in params
        }
        return super().__call__(class_type, *args, applied_instantiation_links=kept, **kwargs)


#: ``--ckpt_path`` values Lightning resolves itself (not a file to check).
SPECIAL_CKPT_PATHS = ("last", "best", "hpc", "registry")


class PdiffCLI(LightningCLI):
    """LightningCLI with the data -> model links of this project, and a ``--ckpt_path`` file checked before
    anything is built (readable with ``weights_only``, no NaN/Inf weights or optimizer states)."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        for name, compute in DATA_LINKS.items():
            parser.link_arguments("data", f"model.init_args.{name}", compute_fn=compute, apply_on="instantiate")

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

    def _add_instantiators(self) -> None:
        # Same as LightningCLI's, with the model's instantiator filtering links (see above).
        self.parser.add_instantiator(
            _AcceptedLinksInstantiator(cli=self, key="model"),
            _get_module_type(self._model_class),
            subclasses=self.subclass_mode_model,
        )
        self.parser.add_instantiator(
            _InstantiatorFn(cli=self, key="data"),
            _get_module_type(self._datamodule_class),
            subclasses=self.subclass_mode_data,
        )


def build_cli(args: Sequence[str] | None = None, run: bool = True, exit_on_error: bool = True) -> LightningCLI:
    """Build (and by default run) the training CLI.

    Args:
        args: Command line (``None``: ``sys.argv``).
        run: Run the subcommand.
        exit_on_error: Print jsonargparse's usage and error and exit on a parse error (as LightningCLI does);
            False raises ``argparse.ArgumentError`` instead (``pdiff`` prints it on one line).
    """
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
    )
