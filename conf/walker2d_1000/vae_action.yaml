# walker2d, 1000-step archive: stage 2 of the VAE recipe. It starts from stage 1's weights (init_weights) and adds the
# action loss at weight 10 (each decoded policy's mean actions against its elite's, on 32 states per policy drawn from
# the elite's observation normaliser), a fresh Adam at 3e-4 on a cosine for 100 epochs. Stage 3 is
# conf/walker2d_1000/vae_action100.yaml. Why, and the figures: docs/training.md and docs/results.md
# ("Why the action loss matters").
#   pdiff fit --config conf/walker2d_1000/vae.yaml && pdiff fit --config conf/walker2d_1000/vae_action.yaml
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:
    latent_shape: [16, 4, 4]
    init_weights: runs/walker2d_1000/vae/checkpoints/last.ckpt
    functional_weight: 10.0
    lr: 3.0e-04
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: data/walker2d_cma_50x50_t1000.safetensors
    val_fraction: 0.0
trainer:
  max_epochs: 100
  gradient_clip_val: 1.0
  default_root_dir: runs/walker2d_1000/vae_action
rollout:
  every_n_epochs: 100
checkpoint:
  monitor: val/action_rel_error
  mode: min
  filename: "epoch{epoch:04d}-action_err{val/action_rel_error:.4f}"
