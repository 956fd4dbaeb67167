# Latent diffusion model for walker2d, conditioned on measures, the measured recipe:
# LatentDiffusionModule's defaults (the paper's UNet size with Fourier features of the measures, the condition also in
# the time embedding, clean-latent prediction, AdamW 1e-3 decayed along a cosine to 1e-5, DPM-Solver++ in 5 steps),
# every elite trained on (val_fraction 0), 1000 epochs, rollouts of the 50-region CVT subset with 10 episodes every
# 250 epochs.
#   pdiff fit --config conf/walker2d/ldm.yaml [--config conf/trainer/gpu.yaml]
# Needs the trained VAE (conf/walker2d/vae.yaml writes runs/walker2d/vae/checkpoints/last.ckpt). The paper's settings:
# conf/paper/walker2d/ldm.yaml.
# Data: the shipped walker2d MAP-Elites archive (docs/archives.md; figures in docs/results.md).
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:                 # measure_dim comes from the archive
    vae_checkpoint: runs/walker2d/vae/checkpoints/last.ckpt
    conditioning: measures
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/walker2d_me_25x25.safetensors
    val_fraction: 0.0
trainer:
  max_epochs: 1000
  default_root_dir: runs/walker2d/ldm
rollout:
  every_n_epochs: 250
