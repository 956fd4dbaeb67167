# Paper replica, latent diffusion model for walker2d: conf/walker2d/ldm.yaml (the paper's settings, same data
# and training) with the research code's UNet (algorithm/train.py of SumeetBatra/diffusion_models:
# ConditionalUNet(channels=64, n_res_blocks=1, channel_multipliers=[1, 2, 4], n_heads=4, d_cond=256,
# attention_levels=[])), i.e. lightning_pdiff.models.ldm.unet.RESEARCH_UNET. Parameter counts and where the
# replica differs: README, "Paper replica".
#   pdiff fit --config conf/paper/walker2d/ldm.yaml [--config conf/trainer/gpu.yaml]
# Needs the trained replica VAE (conf/paper/walker2d/vae.yaml writes runs/paper/walker2d/vae/checkpoints/last.ckpt).
# Data: the shipped walker2d MAP-Elites archive (see README).
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:                 # measure_dim comes from the archive
    vae_checkpoint: runs/paper/walker2d/vae/checkpoints/last.ckpt
    conditioning: measures
    model_channels: 64
    channel_mult: [1, 2, 4]
    num_res_blocks: 1
    num_heads: 4
    d_cond: 256
    unet_options:            # the research code's layout (see ConditionalUNet)
      skip_connections: all  # skips from every input-side layer, one more up block per level
      mid_res_blocks: 1      # middle: ResBlock + spatial transformer
      resample: 3x3          # 3x3 stride-2 conv down, nearest + 3x3 conv up
      spatial_layers: conv3x3
      zero_init: false
    num_train_steps: 600
    beta_schedule: cosine
    prediction_type: epsilon
    cond_dropout: 0.1
    lr: 1.0e-03
    num_sampling_steps: 100
    eta: 0.0
    guidance_scale: 1.0
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/walker2d_me_25x25.safetensors
    batch_size: 32
    val_fraction: 0.1
trainer:
  max_epochs: 500
  default_root_dir: runs/paper/walker2d/ldm
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/paper/walker2d
      name: ldm
  callbacks:
    - class_path: callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 10   # the paper: every 10 epochs
        n_regions: 50        # CVT subset of 50 elites
        num_episodes: 50     # 50 episodes per policy; episode length from the archive
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/paper/walker2d/ldm/checkpoints
        monitor: rollout/mean_error_in_measure
        mode: min
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_last: false      # last.ckpt comes from the checkpoint below
        auto_insert_metric_name: false
        filename: "epoch{epoch:04d}-mem{rollout/mean_error_in_measure:.3f}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:              # the latest epoch, also as last.ckpt (resume: --ckpt_path last)
        dirpath: runs/paper/walker2d/ldm/checkpoints
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_top_k: 1         # no monitor: keeps the most recent
        save_last: true
        auto_insert_metric_name: false
        filename: "latest-epoch{epoch:04d}"
