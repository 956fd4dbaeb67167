# VAE (graph-hypernetwork decoder) for walker2d, the measured recipe: VAEModule's defaults (GHN32 decoder, per-parameter
# archive normalisation, Adam 1e-3 decayed along a cosine to 1e-5), every elite trained on (val_fraction 0:
# reconstruction asks for every elite and the CVT subset's rollouts are the validation; val/loss is then on training
# elites), gradient clipping 1.0, 1000 epochs, rollouts of the 50-region CVT subset with 10 episodes every 50 epochs.
#   pdiff fit --config conf/walker2d/vae.yaml [--config conf/trainer/gpu.yaml]
# The paper's settings: conf/paper/walker2d/vae.yaml.
# Data: the shipped walker2d MAP-Elites archive (docs/archives.md; figures in docs/results.md).
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule   # obs/action sizes and hidden widths come from the archive
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: data/walker2d_me_25x25.safetensors
    val_fraction: 0.0
trainer:
  max_epochs: 1000
  gradient_clip_val: 1.0
  default_root_dir: runs/walker2d/vae
checkpoint:                  # the best epoch by reward ratio (the LDMs: by mean error in measure)
  monitor: rollout/reward_ratio
  mode: max
  filename: "epoch{epoch:04d}-reward_ratio{rollout/reward_ratio:.3f}"
