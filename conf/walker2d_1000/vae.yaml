# walker2d, 1000-step archive (data/walker2d_cma_50x50_t1000.safetensors: 1,235 elites), the measured VAE
# recipe of conf/walker2d/vae_cpu.yaml with fewer epochs: 1,235 elites give 39 steps per epoch, so 300 epochs
# are 11,700 optimiser steps, about the 12,000 of the 366-elite recipe.
#   pdiff fit --config conf/walker2d_1000/vae.yaml
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:
    latent_shape: [4, 4, 4]
    ghn_hidden: 32
    normalize: true
    kl_coef: 1.0e-06
    functional_weight: 0.0
    lr: 1.0e-03
    lr_schedule: cosine
    lr_final_fraction: 0.01
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: data/walker2d_cma_50x50_t1000.safetensors
    batch_size: 32
    val_fraction: 0.0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 300
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  default_root_dir: runs/walker2d_1000/vae
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/walker2d_1000
      name: vae
  callbacks:
    - class_path: callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 25
        n_regions: 50
        num_episodes: 10
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/walker2d_1000/vae/checkpoints
        monitor: rollout/reward_ratio
        mode: max
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_last: false      # last.ckpt comes from the checkpoint below
        auto_insert_metric_name: false
        filename: "epoch{epoch:04d}-reward_ratio{rollout/reward_ratio:.3f}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:              # the latest epoch, also as last.ckpt (resume: --ckpt_path last)
        dirpath: runs/walker2d_1000/vae/checkpoints
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_top_k: 1         # no monitor: keeps the most recent
        save_last: true
        auto_insert_metric_name: false
        filename: "latest-epoch{epoch:04d}"
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
