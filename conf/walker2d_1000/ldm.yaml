# walker2d, 1000-step archive (data/walker2d_cma_50x50_t1000.safetensors: 1,235 elites): the measured LDM recipe of
# conf/walker2d/ldm.yaml (Fourier measure features, condition embedding, clean-latent prediction, cosine decay,
# DPM-Solver++ in 5 steps) on the VAE of conf/walker2d_1000/vae.yaml. 300 epochs of 39 steps are 11,700 optimiser
# steps, about the 12,000 of the 366-elite recipe; rollouts every 100 epochs.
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
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/walker2d_cma_50x50_t1000.safetensors
    val_fraction: 0.0
trainer:
  max_epochs: 300
  default_root_dir: runs/walker2d_1000/ldm
rollout:
  every_n_epochs: 100
