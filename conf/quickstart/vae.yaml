# Quickstart VAE: the walker2d VAE sized for a 2-core CPU (a few minutes). The measured recipe of
# conf/walker2d/vae.yaml with a GHN16 decoder, 80 epochs, a 10% validation split, rollouts of a 25-region CVT subset
# with 4 episodes every 10 epochs.
#   pdiff quickstart   (or: pdiff fit --config conf/quickstart/vae.yaml)
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:
    ghn_hidden: 16
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: data/walker2d_me_25x25.safetensors
    val_fraction: 0.1
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 80
  gradient_clip_val: 1.0
  log_every_n_steps: 5
  default_root_dir: runs/quickstart/vae
rollout:
  every_n_epochs: 10
  n_regions: 25
  num_episodes: 4
checkpoint:                  # the best epoch by reward ratio (the LDMs: by mean error in measure)
  monitor: rollout/reward_ratio
  mode: max
  filename: "epoch{epoch:04d}-reward_ratio{rollout/reward_ratio:.3f}"
