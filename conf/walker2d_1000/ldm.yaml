# walker2d, 1000-step archive (data/walker2d_cma_50x50_t1000.safetensors: 1,235 elites): the measured LDM recipe of
# conf/walker2d/ldm.yaml (Fourier measure features, condition embedding, clean-latent prediction, cosine decay,
# DPM-Solver++ in 5 steps) on stage 3's VAE (conf/walker2d_1000/vae_action100.yaml), at batch 128 with the learning
# rate doubled: 500 epochs of 10 steps (5,000 optimiser steps), rollouts every 250 epochs, 14 min on one core.
# A UNet step costs 0.94 ms per latent at batch 128 against 1.62 at 32 (benchmarks/ldm.py). Measured on the same VAE
# (10 episodes; README "A 1000-step archive"): over seeds 0, 1, 2 coverage ratio 0.927 +- 0.010, QD ratio 0.927 +-
# 0.012 (per seed 0.940 / 0.917 / 0.923; noise floor 1.007; reports/walker2d_1000/ldm_e500_s012). At seed 0, 1000
# epochs (25 min) gave 0.931, against 0.940 here. Batch 32 (lr 1e-3, 1000 epochs = 39,000 steps, 44-51 min) gave
# 0.939 +- 0.011 over the same seeds: for that last 0.01, `--data.init_args.batch_size 32 --model.init_args.lr 1.0e-3
# --trainer.max_epochs 1000`. Latent recall (`pdiff evaluate latents`): 1.000 for all three, the sampled latent a
# median 0.157 of the nearest-neighbour gap from its elite's own at 500 epochs (1000: 0.054).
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
    lr: 2.0e-03
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/walker2d_cma_50x50_t1000.safetensors
    val_fraction: 0.0
    batch_size: 128
trainer:
  max_epochs: 500
  default_root_dir: runs/walker2d_1000/ldm
rollout:
  every_n_epochs: 250
