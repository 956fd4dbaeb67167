# Quickstart LDM: the walker2d measure-conditioned LDM sized for a 2-core CPU (a few minutes): the measured recipe of
# conf/walker2d/ldm.yaml (Fourier features of the measures, the condition also in the time embedding, clean-latent
# prediction, a cosine learning-rate decay, DPM-Solver++ in 5 steps) with 300 epochs, a 10% validation split,
# rollouts of a 25-region CVT subset with 4 episodes every 50 epochs. `pdiff quickstart` passes the VAE checkpoint;
# by hand:
#   pdiff fit --config conf/quickstart/ldm.yaml --model.init_args.vae_checkpoint runs/quickstart/vae/checkpoints/last.ckpt
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:
    vae_checkpoint: runs/quickstart/vae/checkpoints/last.ckpt
    conditioning: measures
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/walker2d_me_25x25.safetensors
    val_fraction: 0.1
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 300
  default_root_dir: runs/quickstart/ldm
rollout:
  every_n_epochs: 50
  n_regions: 25
  num_episodes: 4
