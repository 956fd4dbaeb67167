"""``pdiff sample``: generate one policy with a trained diffusion model and write it as a standalone file.

::

    pdiff sample --checkpoint ldm.ckpt --measures 0.3 0.7 --out policy.safetensors [--render episode.html]
    pdiff sample --checkpoint ldm_text.ckpt --text "run forward quickly" --out policy.safetensors
    pdiff sample --checkpoint ldm.ckpt --text "run forward quickly" --labels labels.json --text-via-measures ...
    pdiff sample --checkpoint ldm.ckpt --measures 0.3 0.7 --best-of 16 --out policy.safetensors

``--best-of K`` is Make-An-Agent's top-k protocol (:mod:`lightning_pdiff.evaluation.best_of`): K policies are
sampled for the request and rolled out as one batch, and the one whose measured measures lie closest to the request
is written; its measures and the distance are printed (and recorded in the file).

The file opens with :func:`lightning_pdiff.load_policy` (torch and safetensors only). The env is recorded in it;
it comes from ``--env/--backend/--episode-length`` where given, else from the archive the model was trained on.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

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
    if args.best_of is not None:
        if args.best_of < 1:
            raise ValueError(f"--best-of must be at least 1, got {args.best_of}")
        if args.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
        if args.chunk_size is not None and args.chunk_size < 1:
            raise ValueError(f"--chunk-size must be at least 1, got {args.chunk_size}")
    if args.render is not None and Path(args.render).resolve() == Path(args.out).resolve():
        raise ValueError("--render and --out name the same file")


def _best_of(args: argparse.Namespace, loaded: Any, condition: dict[str, Any], env: dict[str, Any],
             archive: Archive | None, settings: dict[str, Any]) -> Any:
    """``--best-of K``: K samples rolled out as one batch, the closest to the request kept (warns when the request
    lies far from every training elite)."""
    from lightning_pdiff.evaluation.best_of import FAR_FROM_ELITES, best_of, nearest_elite_distance
    from lightning_pdiff.evaluation.evaluator import Evaluator

    if "measures" not in condition:
        raise ValueError(f"{loaded.path}: --best-of keeps the policy whose measured measures are closest to the "
                         "request, so it needs measures (--measures, or --text with --text-via-measures)")
    request = condition["measures"]
    if archive is not None:
        lower, upper = archive.grid.lower, archive.grid.upper
        gap = nearest_elite_distance(request, np.asarray(archive.measures), lower, upper)
        if gap > FAR_FROM_ELITES:
            print(f"pdiff: warning: the request lies {gap:.3f} from the nearest training elite (measures scaled to "
                  f"the grid bounds; more than {FAR_FROM_ELITES:g}): the model never saw such a behaviour",
                  file=sys.stderr)
    else:
        lower, upper = (0.0,) * len(request), (1.0,) * len(request)
    evaluator = Evaluator(env["name"], loaded.model.policy_spec, num_policies=args.best_of,
                          num_episodes=args.episodes, episode_length=env["episode_length"], backend=env["backend"],
                          chunk_size=args.chunk_size)
    sampling = {k: v for k, v in settings.items() if k != "seed"}
    return best_of(loaded.model, request, args.best_of, evaluator, lower, upper, seed=args.seed, **sampling)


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
    spec = loaded.model.policy_spec
    metadata = policy_metadata(loaded, condition, env, **settings)
    if args.best_of is None:
        generated = generate_policy(loaded, condition, **settings)
        params, obs_mean, obs_var = generated.params[0], generated.obs_mean[0], generated.obs_var[0]
    else:
        import torch

        chosen = _best_of(args, loaded, condition, env, archive, settings)
        i = chosen.chosen
        params, obs_mean, obs_var = (torch.from_numpy(a[i]) for a in (chosen.params, chosen.obs_mean, chosen.obs_var))
        metadata["best_of"] = {**chosen.record(), "episodes": args.episodes, "eval_seed": args.seed}
    save_policy(out, spec, params, obs_mean, obs_var, metadata=metadata, overwrite=args.overwrite)
    print(f"wrote {out}: {spec.describe()}, {spec.num_params:,} parameters, for {env['name']}/{env['backend']}, "
          f"conditioned on {_describe(condition)}")
    if args.best_of is not None:
        _print_best_of(chosen, args.episodes, env["episode_length"])

    if args.render is not None:
        episode = render_episode_html(load_policy(out), args.render, seed=args.seed, overwrite=args.overwrite)
        print(f"wrote {episode.path}: one episode of {env['name']}/{env['backend']}, return "
              f"{episode.episode_return:.2f}, length {episode.length} of {env['episode_length']} steps")
    return 0


def _print_best_of(chosen: Any, episodes: int, episode_length: int) -> None:
    i = chosen.chosen
    if not np.isfinite(chosen.distances[i]):
        print(f"pdiff: warning: none of the {chosen.k} policies gave finite measures; wrote the first",
              file=sys.stderr)
        return
    measured = " ".join(f"{m:.3f}" for m in chosen.measures[i])
    others = " ".join(f"{d:.3f}" for d in chosen.distances)
    print(f"best of {chosen.k}: policy {i} measured measures {measured}, distance {chosen.distances[i]:.3f} to the "
          f"request (measures scaled to the grid bounds), return {chosen.objectives[i]:.2f}, "
          f"{'alive' if chosen.alive[i] else 'fell'} at step {episode_length} ({episodes} episodes); "
          f"distances of the {chosen.k}: {others}")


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
    p.add_argument("--best-of", type=int, metavar="K",
                   help="Make-An-Agent's top-k protocol: sample K policies for the measures, roll them out in one "
                   "batch and keep the one whose measured measures lie closest to the request (printed with the "
                   "distance, measures scaled to the grid bounds); warns when the request lies farther than 0.1 "
                   "from every training elite")
    p.add_argument("--episodes", type=int, default=4,
                   help="with --best-of: episodes per policy, from --seed's reset keys (default 4)")
    p.add_argument("--chunk-size", type=int,
                   help="with --best-of: policies per compiled rollout call (default: from memory)")
    add_env_mismatch_option(p)
    p.set_defaults(func=cmd_sample)
