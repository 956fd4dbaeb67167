# Tiny VAE fit for the tests: a 30-elite walker2d fixture archive with (16, 16) policies, rollouts of a 4-region
# CVT subset (8 policies: 2 slices of 4) with 2 episodes of 50 steps after every validation. Run from a scratch
# folder (paths below are relative to the working directory) and pass the archive:
#   pdiff fit --config tests/conf/vae_tiny.yaml --data.init_args.archive_path ARCHIVE
# Logs in logs/vae_tiny/version_N, checkpoints (the best by reward ratio, the latest as last.ckpt) in
# logs/vae_tiny/checkpoints: `--ckpt_path last` looks there, not in a new logger version.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:                 # obs/action sizes and hidden widths come from the archive
    latent_shape: [4, 4, 4]
    ghn_hidden: 8
    encoder_channels: 8
    encoder_hidden: 16
    normalize: true
    kl_coef: 1.0e-06
    lr: 1.0e-03
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    # archive_path: required, pass --data.init_args.archive_path
    batch_size: 8            # global batch, divided across DDP processes
    val_fraction: 0.2
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 2
  gradient_clip_val: 1.0
  log_every_n_steps: 1
  enable_progress_bar: false
  enable_model_summary: false
  default_root_dir: logs/vae_tiny
rollout:
  every_n_epochs: 1          # also fires in `validate` (current_epoch 0 there)
  n_regions: 4
  num_episodes: 2
  episode_length: 50
  slice_size: 4
checkpoint:
  monitor: rollout/reward_ratio
  mode: max
  filename: "epoch{epoch:03d}-reward_ratio{rollout/reward_ratio:.3f}"
