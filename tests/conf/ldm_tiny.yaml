# Tiny measure-conditioned LDM fit for the tests, over a tiny VAE of a 30-elite walker2d fixture archive with (16, 16)
# policies: the default UNet layout at width 8 (three levels, so the middle is a 1x1 map as at paper size), one epoch,
# rollouts of a 4-region CVT subset (8 policies: 2 slices of 4) with 2 episodes of 50 steps after every validation.
# Run from a scratch folder (paths below are relative to the working directory) and pass the VAE and the archive:
#   pdiff fit --config tests/conf/ldm_tiny.yaml --model.init_args.vae_checkpoint VAE --data.init_args.archive_path ARCHIVE
# Text conditioning: --model.init_args.conditioning text --model.init_args.text_encoder_config '{...}' (a tiny random
# T5) --data.init_args.use_labels true. Logs and checkpoints as tests/conf/vae_tiny.yaml's, in logs/ldm_tiny.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:                 # measure_dim comes from the archive
    # vae_checkpoint: required, pass --model.init_args.vae_checkpoint
    conditioning: measures
    model_channels: 8
    channel_mult: [1, 2, 4]
    norm_groups: 4
    num_heads: 2
    d_cond: 16
    measure_hidden: 16
    measure_fourier_features: 8
    num_train_steps: 100
    local_files_only: true
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    # archive_path: required, pass --data.init_args.archive_path
    batch_size: 8            # global batch, divided across DDP processes
    val_fraction: 0.2
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1
  log_every_n_steps: 1
  enable_progress_bar: false
  enable_model_summary: false
  default_root_dir: logs/ldm_tiny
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
