"""Options and value checks that several ``pdiff`` commands share, declared once.

Command modules import from here and never from each other. Everything here is argparse-level: a value type
refuses bad input with the one-line ``pdiff: error: <option>: ...`` form (exit code 2), before anything is loaded.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lightning_pdiff.archive.files import check_destination

if TYPE_CHECKING:  # imported when used: building the `pdiff` parser must not load the archive readers
    from lightning_pdiff.archive import Archive

#: Seeds the evaluator (and so a rendered episode or composition trial) accepts.
MAX_SEED = 2**32

#: ``--sampler`` values: :data:`lightning_pdiff.models.ldm.SamplerKind`, spelled here so that building the parser
#: loads no model code.
SAMPLERS = ("dpm_solver", "ddim")


class PositiveInts(argparse.Action):
    """``nargs="+"`` of positive whole numbers. Such an option takes every value after it, so given before a
    positional argument (``--grid-dims 25 25 FILE``) it would swallow it: the refusal says where it goes."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs) -> None:
        super().__init__(option_strings, dest, nargs="+", **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        numbers: list[int] = []
        for i, value in enumerate(values):
            try:
                number = int(value)
            except ValueError:
                hint = ""
                if numbers:
                    rest = " ".join(values[i:])
                    hint = (f" ({option_string} takes every value after it: put it after the other arguments, "
                            f"e.g. {parser.prog} {rest} {option_string} {' '.join(map(str, numbers))})")
                parser.error(f"{option_string}: {value!r} is not a whole number{hint}")
            if number <= 0:
                parser.error(f"{option_string}: {number} is not positive (give positive whole numbers)")
            numbers.append(number)
        setattr(namespace, self.dest, numbers)


def env_name(value: str) -> str:
    """An ``--env`` value: one of the registered envs."""
    from lightning_pdiff.envs import ENV_SPECS

    if value not in ENV_SPECS:
        raise argparse.ArgumentTypeError(f"unknown env {value!r} (choose one of {', '.join(sorted(ENV_SPECS))})")
    return value


def finite_float(value: str) -> float:
    """A number that is not NaN or infinite (argparse's ``float`` accepts ``nan`` and ``inf``)."""
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
    if not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"{value!r} is not a finite number (give finite values)")
    return number


def episode_steps(value: str) -> int:
    """An ``--episode-length`` value: a positive whole number of steps (leaving the option out means the
    archive's)."""
    try:
        number = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a whole number of steps") from None
    if number <= 0:
        raise argparse.ArgumentTypeError(
            f"{number} is not a positive number of steps (leave the option out to use the archive's)")
    return number


def text_encoder_folder(value: str) -> str:
    """A ``--text-encoder`` value: an existing folder."""
    if not Path(value).is_dir():
        raise argparse.ArgumentTypeError(
            f"{value!r} is not a folder (pass a folder written by save_pretrained: the text encoder's config and "
            "tokenizer)"
        )
    return value


# ------------------------------------------------------------------------------------------------ reading
def add_read_options(p: argparse.ArgumentParser) -> None:
    """Options every command that reads an archive accepts."""
    p.add_argument("--trust-pickle", action="store_true", help="allow opening pickles (runs code from the file)")
    p.add_argument("--env", type=env_name, help="env name, for files that do not record it (e.g. PPGA pickles)")
    p.add_argument("--backend", help="Brax backend the elites were evaluated with, if the file does not say")
    p.add_argument("--episode-length", type=episode_steps,
                   help="episode length (positive), if the file does not say")
    p.add_argument("--grid-dims", action=PositiveInts, metavar="N",
                   help="grid cells per measure, if the file does not say (after the file arguments)")
    p.add_argument("--hidden-sizes", action=PositiveInts, metavar="H",
                   help="policy hidden widths, for files that do not record them (default 128 128; QDax files: "
                        "required; after the file arguments)")
    p.add_argument("--activation", choices=("relu", "tanh"),
                   help="policy hidden nonlinearity, for files that do not record it (default tanh; QDax files: "
                        "required, relu is its MLP's default)")
    p.add_argument("--final-activation", choices=("none", "tanh"),
                   help="QDax files: the MLP's final_activation (required; only none can be read, a tanh output "
                        "is not the project's clipped linear one)")
    p.add_argument("--drop-nonfinite", action="store_true", help="drop elites with NaN/Inf values instead of failing")


def read_options(args: argparse.Namespace) -> dict[str, Any]:
    """The :func:`~lightning_pdiff.archive.load_archive` arguments that :func:`add_read_options` parsed."""
    return dict(
        trust_pickle=args.trust_pickle,
        env=args.env,
        backend=args.backend,
        episode_length=args.episode_length,
        grid_dims=args.grid_dims,
        hidden_sizes=tuple(args.hidden_sizes) if args.hidden_sizes else None,
        activation=args.activation,
        final_activation=args.final_activation,
        nonfinite="drop" if args.drop_nonfinite else "raise",
    )


def read(args: argparse.Namespace, path: str) -> Archive:
    """The archive at ``path``, read with the command's reading options."""
    from lightning_pdiff.archive import load_archive

    return load_archive(path, **read_options(args))


def refuse_existing(path: Path, overwrite: bool) -> None:
    """Refuse before any work starts: a long run must not end in a refusal, and an existing file is never
    touched unless ``--overwrite`` says so. A directory, or a folder that cannot be written, is refused too
    (:func:`~lightning_pdiff.archive.files.check_destination`)."""
    check_destination(path, overwrite)


# -------------------------------------------------------------------------------------------------- models
def add_text_encoder_option(p: argparse.ArgumentParser) -> None:
    """``--text-encoder DIR`` of the commands that open a text-conditioned checkpoint."""
    p.add_argument("--text-encoder", type=text_encoder_folder, metavar="DIR",
                   help="text models: rebuild the encoder from this save_pretrained folder instead of the files "
                   "the checkpoint carries (or, for older checkpoints, the encoder it names); never downloads")


def add_env_mismatch_option(p: argparse.ArgumentParser) -> None:
    """``--allow-env-mismatch`` of the commands that run a checkpoint with an archive or an ``--env``."""
    p.add_argument("--allow-env-mismatch", action="store_true",
                   help="go on (with a warning) when the archive or --env is of another env than the one the "
                   "checkpoint was trained on; by default that is refused")


def add_sampling_options(p: argparse.ArgumentParser) -> None:
    """The LDM sampling settings a command may override."""
    p.add_argument("--guidance-scale", type=finite_float, help="classifier-free guidance scale (default: the model's)")
    p.add_argument("--num-steps", type=int, help="sampling steps (default: the model's)")
    p.add_argument("--sampler", choices=SAMPLERS,
                   help="diffusion sampler: dpm_solver (DPM-Solver++(2M)) or ddim (default: the model's)")


def add_text_via_measures_option(p: argparse.ArgumentParser) -> None:
    """``--text-via-measures``: a measure LDM answers text labels through the archive's label prior."""
    p.add_argument("--text-via-measures", action="store_true",
                   help="with a measure-conditioned LDM and --labels: condition on the labels, each turned into the "
                   "measures of an archive elite that carries it, which the LDM then generates for")


def text_via_measures(loaded: Any, archive: Archive, labels_path: Path | None) -> Any:
    """The :class:`~lightning_pdiff.models.ldm.label_prior.TextViaMeasures` generator of ``--text-via-measures``
    for ``loaded``, with the label prior of ``archive``'s labels (read from ``labels_path``).

    Raises:
        ValueError: no ``--labels``, or the checkpoint is not a measure-conditioned LDM (the message names it).
    """
    from lightning_pdiff.models.ldm.label_prior import LabelMeasurePrior, TextViaMeasures

    if labels_path is None or archive.labels is None:
        raise ValueError("--text-via-measures needs --labels (the labels JSON its prior reads)")
    if loaded.kind != "ldm" or loaded.conditioning != "measures":
        what = "a VAE" if loaded.kind != "ldm" else f"a {loaded.conditioning}-conditioned LDM"
        raise ValueError(f"{loaded.path}: --text-via-measures needs a measure-conditioned LDM, this is {what}")
    try:
        return TextViaMeasures(loaded.model, LabelMeasurePrior(archive.labels, archive.measures))
    except ValueError as e:
        raise ValueError(f"{labels_path}: {e}") from e


def check_sampling(num_steps: int | None, seed: int | None = None) -> None:
    """Refuse a non-positive ``--num-steps`` and a ``--seed`` outside ``[0, 2**32)``."""
    if seed is not None and not 0 <= seed < MAX_SEED:
        raise ValueError(f"--seed must lie in [0, 2**32), got {seed}")
    if num_steps is not None and num_steps <= 0:
        raise ValueError(f"--num-steps must be positive, got {num_steps}")
