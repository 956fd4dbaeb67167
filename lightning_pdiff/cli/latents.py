"""``pdiff evaluate latents``: the latent recall of a measure-conditioned LDM (seconds, no rollouts)::

    pdiff evaluate latents --checkpoint runs/walker2d/ldm/checkpoints/last.ckpt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lightning_pdiff.cli.options import (
    add_env_mismatch_option,
    add_read_options,
    add_sampling_options,
    check_sampling,
    read_options,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "latents",
        help="how often the LDM's sample for an elite's measures lands on that elite's own latent (no rollouts)",
        description="Latent recall (lightning_pdiff.evaluation.latents): condition on every elite's measures, "
        "sample, and compare with the VAE's latent of that elite.",
    )
    p.add_argument("--checkpoint", required=True, type=Path, help="a measure-conditioned LDM checkpoint")
    p.add_argument("--archive", help="default: the archive the model was trained on")
    add_sampling_options(p)
    p.add_argument("--seed", type=int, default=0, help="sampling seed")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    add_read_options(p)
    add_env_mismatch_option(p)
    p.set_defaults(func=cmd_latents)


def cmd_latents(args: argparse.Namespace) -> int:
    import torch

    from lightning_pdiff.evaluation.latents import latent_recall
    from lightning_pdiff.models.loading import load_generator, model_archive

    check_sampling(args.num_steps, args.seed)
    loaded = load_generator(args.checkpoint)
    archive_path, archive = model_archive(loaded, args.archive, allow_env_mismatch=args.allow_env_mismatch,
                                          **read_options(args))
    with torch.no_grad():
        report = latent_recall(loaded.model, archive, args.guidance_scale, args.num_steps, args.seed, args.sampler)
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{report['num_elites']} elites of {archive_path}")
    print(f"recall (nearest archive latent is the requested elite's)  {report['recall']:.3f}")
    print(f"median |z_sampled - z_own| / nearest-neighbour gap         {report['median_relative_error']:.3f}")
    print(f"mean |z_sampled - z_own| {report['mean_latent_error']:.4f}, median gap {report['median_neighbour_gap']:.4f}, "
          f"latent std {report['latent_std']:.4f}")
    return 0
