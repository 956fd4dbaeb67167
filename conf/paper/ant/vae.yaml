# Paper replica, VAE for ant: the paper's hyperparameters and training, on the data of
# conf/ant/vae.yaml, with the research code's networks (SumeetBatra/diffusion_models): its full-resolution CNN
# encoder and its graph-hypernetwork decoder (MLP_GHN: every weight matrix sliced from one predicted
# max-size matrix) with its obs-normaliser decoder. Parameter counts and where the replica differs:
# docs/training.md, "Paper replica".
#   pdiff fit --config conf/paper/ant/vae.yaml [--config conf/trainer/gpu.yaml]
# Data: make an archive first, e.g.
#   pdiff archive generate --env ant --out data/ant.safetensors --float16
# or convert a PPGA/pyribs one: pdiff archive convert SRC data/ant.safetensors --trust-pickle --env ant
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:                 # obs/action sizes and hidden widths come from the archive
    latent_shape: [4, 4, 4]
    ghn_hidden: 16
    encoder_type: research   # the research code's encoder and decoder
    decoder_type: research
    normalize: true
    kl_coef: 1.0e-06
    functional_weight: 0.0
    lr: 1.0e-04
    lr_schedule: constant
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: data/ant.safetensors
    batch_size: 32           # global batch, divided across DDP processes
    val_fraction: 0.1
trainer:
  max_epochs: 500
  gradient_clip_val: 1.0
  default_root_dir: runs/paper/ant/vae
rollout:                     # the paper: every 10 epochs, 50 episodes per policy of the 50-region CVT subset
  every_n_epochs: 10
  num_episodes: 50
checkpoint:                  # the best epoch by reward ratio (the LDMs: by mean error in measure)
  monitor: rollout/reward_ratio
  mode: max
  filename: "epoch{epoch:04d}-reward_ratio{rollout/reward_ratio:.3f}"
