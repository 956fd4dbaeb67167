# walker2d, 1000-step archive (data/walker2d_cma_50x50_t1000.safetensors: 1,235 elites), stage 1 of the measured
# VAE recipe: the parameter loss, a 16x4x4 latent (256 numbers per policy; 4x4x4 reached coverage ratio 0.695,
# this 0.715), 300 epochs (39 steps each: 11,700 optimiser steps), rollouts every 100 epochs. Stage 2,
# conf/walker2d_1000/vae_action.yaml, fine-tunes it with the action loss (coverage ratio 0.755 -> 0.854 at 2 episodes).
# 200 epochs save 7 min but cost the chain: stage 3's action error 0.092 -> 0.103, coverage ratio 0.923 -> 0.902
# (10 episodes, seed 0, reports/walker2d_1000/recipe31_vae_s0).
#   pdiff fit --config conf/walker2d_1000/vae.yaml          # about 22 min on one core (200 epochs: 15.0 min)
#   pdiff fit --config conf/walker2d_1000/vae_action.yaml   # then this, 7.7 min (and vae_action100.yaml, 17 min)
# The checkpoint kept as "best" is the one with the lowest val/action_rel_error: over 9 checkpoints of two runs it
# ranked them as the whole archive's coverage ratio does (Spearman -0.93; the CVT-50 subset's coverage ratio +0.73,
# the parameter loss -0.72; benchmarks/monitor_tracking.py). With val_fraction 0 it is every elite, rollout-free.
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:
    latent_shape: [16, 4, 4]
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: data/walker2d_cma_50x50_t1000.safetensors
    val_fraction: 0.0
trainer:
  max_epochs: 300
  gradient_clip_val: 1.0
  default_root_dir: runs/walker2d_1000/vae
rollout:
  every_n_epochs: 100
checkpoint:                  # the best epoch by the whole archive's action error (see above)
  monitor: val/action_rel_error
  mode: min
  filename: "epoch{epoch:04d}-action_err{val/action_rel_error:.4f}"
