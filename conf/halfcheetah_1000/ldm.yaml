# halfcheetah, 1000-step archive: the LDM of the walker2d 1000-step recipe (conf/walker2d_1000/ldm.yaml, the same settings)
# on stage 3's VAE (conf/halfcheetah_1000/vae_action100.yaml): measure conditioning on the two feet's contact fractions.
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:
    vae_checkpoint: runs/halfcheetah_1000/vae_action100/checkpoints/last.ckpt
    conditioning: measures
    lr: 2.0e-03
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: runs/archives/halfcheetah_cma_50x50_t1000.safetensors
    val_fraction: 0.0
    batch_size: 128
trainer:
  max_epochs: 500
  default_root_dir: runs/halfcheetah_1000/ldm
rollout:
  every_n_epochs: 250
