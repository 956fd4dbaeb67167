"""How precisely a measure-conditioned LDM reproduces the archive's own latents (no rollouts: seconds).

For every elite, sample a latent conditioned on its measures and compare it with the VAE's posterior mean of
that elite: the error relative to the typical gap between neighbouring elites' latents, and the share of
samples whose nearest archive latent is the requested elite's own ("recall"). A model whose samples land on
the wrong elite cannot reconstruct the archive, however good the VAE.

    python scripts/ldm_latent_recall.py runs/walker2d_cpu/ldm_cond_emb/checkpoints/last.ckpt [--guidance 1.0]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from lightning_pdiff.data import LatentDataModule
from lightning_pdiff.models.loading import load_generator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--archive", default=None, help="default: the archive the model was trained on")
    parser.add_argument("--guidance", type=float, default=None)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    loaded = load_generator(args.checkpoint)
    model = loaded.model
    if model.hparams.conditioning != "measures":
        raise SystemExit("only measure-conditioned models")
    dm = LatentDataModule(args.archive or loaded.archive_path, val_fraction=0.0)
    dm.setup("fit")
    archive = dm.archive
    rows = np.arange(len(archive))
    with torch.no_grad():
        own = torch.cat([m for _, m in model._encode_rows(dm, rows)]).flatten(1)
        measures = torch.from_numpy(np.array(archive.measures, dtype=np.float32))
        gen = model.sample_latents(measures=measures, guidance_scale=args.guidance, num_steps=args.steps,
                                   seed=args.seed).flatten(1)
    d_own = (gen - own).norm(dim=1)
    pair = torch.cdist(own, own)
    pair.fill_diagonal_(float("inf"))
    nn_gap = pair.min(dim=1).values
    nearest = torch.cdist(gen, own).argmin(dim=1)
    recall = (nearest == torch.arange(len(own))).float().mean().item()
    print(f"elites {len(own)}  latent std {own.std().item():.4f}")
    print(f"mean |z_gen - z_own| {d_own.mean().item():.4f}  median nearest-elite gap {nn_gap.median().item():.4f}")
    print(f"relative error (|z_gen - z_own| / own nearest gap): median {(d_own / nn_gap).median().item():.3f}")
    print(f"recall (nearest archive latent is the requested elite's) {recall:.3f}")


if __name__ == "__main__":
    main()
