"""``pdiff sample``: generate one policy with a trained diffusion model and write it as a standalone file.

::

    pdiff sample --checkpoint ldm.ckpt --measures 0.3 0.7 --out policy.safetensors [--render episode.html]
    pdiff sample --checkpoint ldm_text.ckpt --text "run forward quickly" --out policy.safetensors
    pdiff sample --checkpoint ldm.ckpt --text "run forward quickly" --labels labels.json --text-via-measures ...

The file opens with :func:`lightning_pdiff.load_policy` (torch and safetensors only). The env is recorded in it;
it comes from ``--env/--backend/--episode-length`` where given, else from the archive the model was trained on.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lightning_pdiff.cli.options import (
    add_env_mismatch_option,
    add_sampling_options,
    add_text_encoder_option,
    add_text_via_measures_option,
    check_sampling,
    env_name,
    episode_steps,
    finite_float,
    refuse_existing,
    text_via_measures,
)

if TYPE_CHECKING:  # imported when used: building the `pdiff` parser must not load Lightning
    from lightning_pdiff.archive import Archive

def _warn_outside_grid(measures: list[float], archive: Archive | None) -> None:
    """A measure outside the archive's grid asks the model for something it never saw: say so, do not refuse."""
    if archive is None:
        return
    for i, (m, (lo, hi)) in enumerate(zip(measures, archive.grid.ranges)):
        if not lo <= m <= hi:
            print(f"pdiff: warning: measure {i} = {m:g} lies outside the archive's range [{lo:g}, {hi:g}]",
                  file=sys.stderr)


def _describe(condition: dict[str, Any]) -> str:
    measures = " ".join(f"{m:g}" for m in condition.get("measures", ()))
    if "text" in condition and measures:
        return f"text {condition['text']!r} through the label prior's measures {measures}"
    if measures:
        return "measures " + measures
    return f"text {condition['text']!r}"


def _via_measures(args: argparse.Namespace, loaded: Any, archive: Archive | None, why_no_archive: str
                  ) -> dict[str, Any]:
    """``--text-via-measures``: the measures of an elite labelled ``--text`` (drawn with ``--seed``), and the text."""
    from lightning_pdiff.data.datamodules import load_labels_json

    if args.text is None:
        raise ValueError("--text-via-measures needs --text")
    if archive is None:
        raise ValueError(f"{loaded.path}: --text-via-measures needs the training archive ({why_no_archive})")
    if args.labels is not None:
        archive.labels = load_labels_json(args.labels, len(archive))
    generator = text_via_measures(loaded, archive, args.labels)
    try:
        measures = generator.prior.sample([args.text], seed=args.seed)[0]
    except ValueError as e:
        raise ValueError(f"{args.labels}: {e}") from e
    return {"measures": [float(m) for m in measures], "text": args.text, "via": "label prior"}


def _check_args(args: argparse.Namespace) -> None:
    check_sampling(args.num_steps, args.seed)
    if args.render is not None and Path(args.render).resolve() == Path(args.out).resolve():
        raise ValueError("--render and --out name the same file")


def cmd_sample(args: argparse.Namespace) -> int:
    """Check everything cheap first (outputs, checkpoint, condition, env), then sample, write, render."""
    from lightning_pdiff.deploy import (
        generate_policy,
        load_policy,
        policy_condition,
        policy_metadata,
        render_episode_html,
        save_policy,
    )
    from lightning_pdiff.envs import check_backend

    _check_args(args)
    out = Path(args.out)
    refuse_existing(out, args.overwrite)
    if args.render is not None:
        refuse_existing(Path(args.render), args.overwrite)
    from lightning_pdiff.models.loading import load_generator, model_env, training_archive_if_readable

    loaded = load_generator(args.checkpoint, text_encoder=args.text_encoder)
    archive, why_no_archive = training_archive_if_readable(loaded)
    if args.text_via_measures:
        condition = _via_measures(args, loaded, archive, why_no_archive)
    else:
        condition = policy_condition(loaded, args.measures, args.text)
    env = model_env(loaded, archive, why_no_archive, args.env, args.backend, args.episode_length,
                    allow_env_mismatch=args.allow_env_mismatch)
    if args.render is not None:
        check_backend(env["backend"])  # Brax v1 or an unknown backend cannot be replayed
    if "measures" in condition:
        _warn_outside_grid(condition["measures"], archive)

    settings = dict(seed=args.seed, guidance_scale=args.guidance_scale, num_steps=args.num_steps, sampler=args.sampler)
    generated = generate_policy(loaded, condition, **settings)
    spec = loaded.model.policy_spec
    save_policy(out, spec, generated.params[0], generated.obs_mean[0], generated.obs_var[0],
                metadata=policy_metadata(loaded, condition, env, **settings), overwrite=args.overwrite)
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
    add_text_via_measures_option(p)
    p.add_argument("--labels", type=Path, help="with --text-via-measures: labels JSON {elite index: label} of the "
                   "training archive (e.g. from `pdiff archive label`)")
    p.add_argument("--out", required=True, help="policy file to write (.safetensors)")
    p.add_argument("--overwrite", action="store_true", help="replace --out (and --render) if they exist")
    p.add_argument("--seed", type=int, default=0, help="sampling seed (also the rendered episode's start state)")
    add_sampling_options(p)
    p.add_argument("--render", metavar="HTML", help="also roll one episode in Brax and write its HTML replay")
    p.add_argument("--env", type=env_name, help="env name (default: the training archive's)")
    p.add_argument("--backend", help="Brax backend (default: the training archive's)")
    p.add_argument("--episode-length", type=episode_steps,
                   help="episode length, a positive number of steps (default: the training archive's)")
    add_env_mismatch_option(p)
    p.set_defaults(func=cmd_sample)
