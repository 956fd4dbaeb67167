# Paper replica, latent diffusion model for hopper: the paper's settings and training, on the data
# of conf/hopper/ldm.yaml, with the research code's UNet (algorithm/train.py of SumeetBatra/diffusion_models:
# ConditionalUNet(channels=64, n_res_blocks=1, channel_multipliers=[1, 2, 4], n_heads=4, d_cond=256,
# attention_levels=[])), i.e. lightning_pdiff.models.ldm.unet.RESEARCH_UNET. Parameter counts and where the
# replica differs: docs/training.md, "Paper replica".
#   pdiff fit --config conf/paper/hopper/ldm.yaml [--config conf/trainer/gpu.yaml]
# Needs the trained replica VAE (conf/paper/hopper/vae.yaml writes runs/paper/hopper/vae/checkpoints/last.ckpt).
# Data: make an archive first, e.g.
#   pdiff archive generate --env hopper --out data/hopper.safetensors --float16
# or convert a PPGA/pyribs one: pdiff archive convert SRC data/hopper.safetensors --trust-pickle --env hopper
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:                 # measure_dim comes from the archive
    vae_checkpoint: runs/paper/hopper/vae/checkpoints/last.ckpt
    conditioning: measures
    measure_fourier_features: 0  # raw measures into the measure MLP
    model_channels: 64
    channel_mult: [1, 2, 4]
    num_res_blocks: 1
    num_heads: 4
    d_cond: 256
    condition_embedding: false  # the condition only through cross-attention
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
    lr_schedule: constant
    sampler: ddim
    num_sampling_steps: 100
    eta: 0.0
    guidance_scale: 1.0
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/hopper.safetensors
    batch_size: 32
    val_fraction: 0.1
trainer:
  max_epochs: 500
  default_root_dir: runs/paper/hopper/ldm
rollout:                     # the paper: every 10 epochs, 50 episodes per policy of the 50-region CVT subset
  every_n_epochs: 10
  num_episodes: 50
