# walker2d, 1000-step archive: stage 3 of the measured VAE recipe. It starts from stage 2's weights
# (conf/walker2d_1000/vae_action.yaml) and weighs the action loss 10x more (functional_weight 100): a fresh Adam at
# 3e-4 on a cosine over 250 epochs. The parameter loss grows while the action error falls: the decoder trades
# weight accuracy for behaviour. Whole-archive action error (val/action_rel_error): 0.164 at epoch 0, 0.112 after
# 100 epochs (the earlier length), 0.092 after 250. At 10 episodes over seeds 0, 1, 2
# (reports/walker2d_1000/vae_action100_e250_s012, 2-core AMD EPYC): coverage ratio 0.926 +- 0.008, QD ratio
# 0.930 +- 0.008, reward ratio 1.012, against a noise floor of 1.007 / 1.008 (100 epochs, seed 0: 0.909 / 0.911).
# The checkpoint kept as best is the one with the lowest val/action_rel_error.
#   pdiff fit --config conf/walker2d_1000/vae.yaml            # stage 1, about 22 min on one core
#   pdiff fit --config conf/walker2d_1000/vae_action.yaml     # stage 2, 7.7 min
#   pdiff fit --config conf/walker2d_1000/vae_action100.yaml  # stage 3, 17 min
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:
    latent_shape: [16, 4, 4]
    init_weights: runs/walker2d_1000/vae_action/checkpoints/last.ckpt
    functional_weight: 100.0
    lr: 3.0e-04
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: data/walker2d_cma_50x50_t1000.safetensors
    val_fraction: 0.0
trainer:
  max_epochs: 250
  gradient_clip_val: 1.0
  default_root_dir: runs/walker2d_1000/vae_action100
rollout:
  every_n_epochs: 100
checkpoint:
  monitor: val/action_rel_error
  mode: min
  filename: "epoch{epoch:04d}-action_err{val/action_rel_error:.4f}"
