# walker2d, 1000-step archive (data/walker2d_cma_50x50_t1000.safetensors: 1,235 elites), the measured VAE recipe of
# conf/walker2d/vae.yaml with fewer epochs: 1,235 elites give 39 steps per epoch, so 300 epochs are 11,700 optimiser
# steps, about the 12,000 of the 366-elite recipe; rollouts every 25 epochs.
#   pdiff fit --config conf/walker2d_1000/vae.yaml
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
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
  every_n_epochs: 25
checkpoint:                  # the best epoch by reward ratio (the LDMs: by mean error in measure)
  monitor: rollout/reward_ratio
  mode: max
  filename: "epoch{epoch:04d}-reward_ratio{rollout/reward_ratio:.3f}"
