"""``pdiff sample``: generate one policy with a trained diffusion model and write it as a standalone file.

::

    pdiff sample --checkpoint ldm.ckpt --measures 0.3 0.7 --out policy.safetensors [--render episode.html]
    pdiff sample --checkpoint ldm_text.ckpt --text "run forward quickly" --out policy.safetensors

The file opens with :func:`lightning_pdiff.load_policy` (torch and safetensors only). The env is recorded in it;
it comes from ``--env/--backend/--episode-length`` where given, else from the archive the model was trained on.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from lightning_pdiff.cli.archive import env_name, refuse_existing

if TYPE_CHECKING:  # imported when used: building the `pdiff` parser must not load Lightning
    from lightning_pdiff.archive import Archive
    from lightning_pdiff.models.loading import LoadedModel
    from lightning_pdiff.models.protocols import GeneratedPolicies

#: Seeds the evaluator (and so the rendered episode) accepts.
MAX_SEED = 2**32


def finite_float(value: str) -> float:
    """A number that is not NaN or infinite (argparse's ``float`` accepts ``nan`` and ``inf``)."""
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
    if not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"{value!r} is not a finite number (give finite values)")
    return number


def text_encoder_folder(value: str) -> str:
    """A ``--text-encoder`` value: an existing folder."""
    if not Path(value).is_dir():
        raise argparse.ArgumentTypeError(
            f"{value!r} is not a folder (pass a folder written by save_pretrained: the text encoder's config and "
            "tokenizer)"
        )
    return value


def add_text_encoder_option(p: argparse.ArgumentParser) -> None:
    """``--text-encoder DIR`` of the commands that open a text-conditioned checkpoint."""
    p.add_argument("--text-encoder", type=text_encoder_folder, metavar="DIR",
                   help="text models: rebuild the encoder from this save_pretrained folder instead of the files "
                   "the checkpoint carries (or, for older checkpoints, the encoder it names); never downloads")


def _condition(args: argparse.Namespace, loaded: LoadedModel) -> dict[str, Any]:
    """``{"measures": [k floats]}`` or ``{"text": str}``, checked against the model's conditioning."""
    conditioning = loaded.conditioning
    hparams = loaded.model.hparams
    if conditioning == "measures":
        if args.measures is None:
            raise ValueError(f"{loaded.path}: is conditioned on measures: pass --measures with "
                             f"{hparams.measure_dim} values, not --text")
        if len(args.measures) != hparams.measure_dim:
            raise ValueError(f"{loaded.path}: expects {hparams.measure_dim} measures, got {len(args.measures)} "
                             f"({' '.join(map(str, args.measures))})")
        return {"measures": [float(m) for m in args.measures]}
    if args.text is None:
        raise ValueError(f"{loaded.path}: is conditioned on text: pass --text \"...\", not --measures")
    if not args.text.strip():
        raise ValueError("--text is empty")
    return {"text": args.text}


def _training_archive(loaded: LoadedModel) -> tuple[Archive | None, str]:
    """The archive the model was trained on, or ``None`` with the reason it cannot be read."""
    from lightning_pdiff.archive import ArchiveError, load_archive

    if loaded.archive_path is None:
        return None, "the checkpoint does not record its training archive"
    try:
        path = loaded.training_archive()
    except FileNotFoundError:
        return None, f"its training archive {loaded.archive_path} is not found"
    try:
        return load_archive(path), ""
    except (ArchiveError, OSError) as e:
        return None, f"its training archive cannot be read: {e}"


def _env_settings(
    args: argparse.Namespace, loaded: LoadedModel, archive: Archive | None, why_no_archive: str
) -> dict[str, Any]:
    """Env name, backend and episode length: the command line first, then the training archive."""
    from lightning_pdiff.envs import ENV_SPECS
    from lightning_pdiff.envs.locomotion import BRAX_V1

    recorded = archive.env if archive is not None else None
    name = args.env or (recorded.name if recorded else None)
    if name is None:
        reason = why_no_archive or f"its training archive {loaded.archive_path} does not record one"
        raise ValueError(f"{loaded.path}: the env is unknown ({reason}): pass --env (one of {sorted(ENV_SPECS)})")
    if name not in ENV_SPECS:
        raise ValueError(f"unknown env {name!r}; known: {sorted(ENV_SPECS)}")
    backend = args.backend or (recorded.backend if recorded else "spring")
    episode_length = args.episode_length or (recorded.episode_length if recorded else 1000)
    spec = loaded.model.policy_spec
    env_spec = ENV_SPECS[name]
    # ENV_SPECS hold current Brax's sizes; Brax v1 (PPGA archives) had other observations, so no check there.
    if backend != BRAX_V1 and (spec.obs_dim, spec.action_dim) != (env_spec.obs_dim, env_spec.action_dim):
        raise ValueError(f"{loaded.path}: generates {spec.describe()}, which does not fit {name} "
                         f"(obs={env_spec.obs_dim}, act={env_spec.action_dim})")
    return {"name": name, "backend": backend, "episode_length": int(episode_length)}


def _warn_outside_grid(measures: list[float], archive: Archive | None) -> None:
    """A measure outside the archive's grid asks the model for something it never saw: say so, do not refuse."""
    if archive is None:
        return
    for i, (m, (lo, hi)) in enumerate(zip(measures, archive.grid.ranges)):
        if not lo <= m <= hi:
            print(f"pdiff: warning: measure {i} = {m:g} lies outside the archive's range [{lo:g}, {hi:g}]",
                  file=sys.stderr)


def _describe(condition: dict[str, Any]) -> str:
    if "measures" in condition:
        return "measures " + " ".join(f"{m:g}" for m in condition["measures"])
    return f"text {condition['text']!r}"


def _check_args(args: argparse.Namespace) -> None:
    if not 0 <= args.seed < MAX_SEED:
        raise ValueError(f"--seed must lie in [0, 2**32), got {args.seed}")
    if args.num_steps is not None and args.num_steps <= 0:
        raise ValueError(f"--num-steps must be positive, got {args.num_steps}")
    if args.episode_length is not None and args.episode_length <= 0:
        raise ValueError(f"--episode-length must be positive, got {args.episode_length}")
    if args.render is not None and Path(args.render).resolve() == Path(args.out).resolve():
        raise ValueError("--render and --out name the same file")


def _generate(loaded: LoadedModel, condition: dict[str, Any], args: argparse.Namespace) -> GeneratedPolicies:
    """One :class:`~lightning_pdiff.models.protocols.GeneratedPolicies` for the condition."""
    model = loaded.model
    kwargs = dict(guidance_scale=args.guidance_scale, num_steps=args.num_steps, seed=args.seed)
    if "measures" in condition:
        return model.generate(measures=torch.tensor([condition["measures"]], dtype=torch.float32), **kwargs)
    return model.generate(texts=[condition["text"]], **kwargs)


def _metadata(
    args: argparse.Namespace, loaded: LoadedModel, condition: dict[str, Any], env: dict[str, Any]
) -> dict[str, Any]:
    """What the policy file records about how the policy was made."""
    from lightning_pdiff import __version__

    hparams = loaded.model.hparams
    return {
        "env": env,
        "conditioning": loaded.conditioning,
        "condition": condition,
        "seed": args.seed,
        "guidance_scale": float(hparams.guidance_scale if args.guidance_scale is None else args.guidance_scale),
        "num_steps": int(hparams.num_sampling_steps if args.num_steps is None else args.num_steps),
        "checkpoint": str(Path(loaded.path).resolve()),
        "checkpoint_epoch": loaded.epoch,
        "archive": loaded.archive_path,
        "lightning_pdiff_version": __version__,
    }


def cmd_sample(args: argparse.Namespace) -> int:
    """Check everything cheap first (outputs, checkpoint, condition, env), then sample, write, render."""
    from lightning_pdiff.deploy import load_policy, render_episode_html, save_policy
    from lightning_pdiff.envs import check_backend

    _check_args(args)
    out = Path(args.out)
    refuse_existing(out, args.overwrite)
    if args.render is not None:
        refuse_existing(Path(args.render), args.overwrite)
    from lightning_pdiff.models.loading import load_generator

    loaded = load_generator(args.checkpoint, text_encoder=args.text_encoder)
    condition = _condition(args, loaded)
    archive, why_no_archive = _training_archive(loaded)
    env = _env_settings(args, loaded, archive, why_no_archive)
    if args.render is not None:
        check_backend(env["backend"])  # Brax v1 or an unknown backend cannot be replayed
    if "measures" in condition:
        _warn_outside_grid(condition["measures"], archive)

    generated = _generate(loaded, condition, args)
    spec = loaded.model.policy_spec
    save_policy(out, spec, generated.params[0], generated.obs_mean[0], generated.obs_var[0],
                metadata=_metadata(args, loaded, condition, env), overwrite=args.overwrite)
    print(f"wrote {out}: {spec.describe()}, {spec.num_params:,} parameters, for {env['name']}/{env['backend']}, "
          f"conditioned on {_describe(condition)}")

    if args.render is not None:
        episode = render_episode_html(load_policy(out), args.render, seed=args.seed, overwrite=args.overwrite)
        print(f"wrote {episode.path}: one episode of {env['name']}/{env['backend']}, return "
              f"{episode.episode_return:.2f}, length {episode.length} of {env['episode_length']} steps")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sample", help="generate one policy and write it as a standalone file")
    p.add_argument("--checkpoint", required=True, help="a latent diffusion model checkpoint (pdiff fit)")
    condition = p.add_mutually_exclusive_group(required=True)
    condition.add_argument("--measures", type=finite_float, nargs="+", metavar="M", help="target measures (k values)")
    condition.add_argument("--text", help="text description of the behaviour (text-conditioned models)")
    add_text_encoder_option(p)
    p.add_argument("--out", required=True, help="policy file to write (.safetensors)")
    p.add_argument("--overwrite", action="store_true", help="replace --out (and --render) if they exist")
    p.add_argument("--seed", type=int, default=0, help="sampling seed (also the rendered episode's start state)")
    p.add_argument("--guidance-scale", type=finite_float,
                   help="classifier-free guidance scale (default: the model's)")
    p.add_argument("--num-steps", type=int, help="DDIM sampling steps (default: the model's)")
    p.add_argument("--render", metavar="HTML", help="also roll one episode in Brax and write its HTML replay")
    p.add_argument("--env", type=env_name, help="env name (default: the training archive's)")
    p.add_argument("--backend", help="Brax backend (default: the training archive's)")
    p.add_argument("--episode-length", type=int, help="episode length (default: the training archive's)")
    p.set_defaults(func=cmd_sample)
