# walker2d, 1000-step archive (data/walker2d_cma_50x50_t1000.safetensors): stage 1 of the VAE recipe, the parameter
# loss with a 16x4x4 latent for 300 epochs, which gets the decoder near the archive before the action loss of stage 2
# (conf/walker2d_1000/vae_action.yaml) makes the policies act like their elites. The kept "best" checkpoint has the
# lowest val/action_rel_error, which ranks checkpoints as the whole archive's coverage does.
# Why, and the figures: docs/training.md ("The 1000-step recipe") and docs/results.md ("The 1000-step archive").
#   pdiff fit --config conf/walker2d_1000/vae.yaml
# `pdiff distill ARCHIVE --out DIR` runs the four stages on any archive, their budgets in optimiser steps (these
# epochs on this archive; tests/test_distill.py holds its plan equal to these configs).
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
