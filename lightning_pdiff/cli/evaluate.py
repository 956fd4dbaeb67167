"""``pdiff evaluate ...``: measure a trained model against its archive in Brax.

* ``reconstruct``: condition on every filled cell, roll out, rebuild the archive, compare with the originals.
* ``baseline``: the same report for a non-generative baseline (PCA of the archive's parameters).
* ``merge``: one report from reconstruct (or baseline) reports of the same evaluation over different seeds.
* ``compose``: sequential behaviour composition (a new generated policy every segment of an episode).
* ``latents``: latent recall of a measure-conditioned LDM (seconds, no rollouts).
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from lightning_pdiff.cli import compose, latents, reconstruct

    p = sub.add_parser("evaluate", help="evaluate a trained model (reconstruction, baseline, merge, composition, latent recall)")
    evaluate_sub = p.add_subparsers(dest="evaluate_command", required=True)
    reconstruct.register(evaluate_sub)
    compose.register(evaluate_sub)
    latents.register(evaluate_sub)
