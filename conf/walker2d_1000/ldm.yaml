# walker2d, 1000-step archive (data/walker2d_cma_50x50_t1000.safetensors: 1,235 elites): the measured LDM recipe of
# conf/walker2d/ldm.yaml (Fourier measure features, condition embedding, clean-latent prediction, cosine decay,
# DPM-Solver++ in 5 steps) on stage 3's VAE (conf/walker2d_1000/vae_action100.yaml). 1000 epochs of 39 steps
# (39,000 optimiser steps, the paper's epoch count; 44 min on one core), rollouts every 100 epochs. Measured (10
# episodes, seed 0, noise floor 1.002): coverage ratio 0.874 at 300 epochs -> 0.895 at 1000, QD ratio 0.864 -> 0.899,
# the VAE's own 0.909 / 0.911. `pdiff evaluate latents`: the sampled latent's median distance to its elite's own
# fell from 0.586 to 0.059 of the nearest-neighbour gap (recall 0.980 -> 1.000).
#   pdiff fit --config conf/walker2d_1000/ldm.yaml
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:
    vae_checkpoint: runs/walker2d_1000/vae_action100/checkpoints/last.ckpt
    conditioning: measures
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/walker2d_cma_50x50_t1000.safetensors
    val_fraction: 0.0
trainer:
  max_epochs: 1000
  default_root_dir: runs/walker2d_1000/ldm
rollout:
  every_n_epochs: 100
