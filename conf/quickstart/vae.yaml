# Quickstart VAE: the walker2d VAE sized for a 2-core CPU (a few minutes). Differences from
# conf/walker2d/vae.yaml: a higher learning rate, decayed along a cosine, and few epochs; rollouts of a
# 25-region CVT subset with 4 episodes every 10 epochs.
#   pdiff quickstart   (or: pdiff fit --config conf/quickstart/vae.yaml)
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:
    latent_shape: [4, 4, 4]
    ghn_hidden: 16
    normalize: true
    kl_coef: 1.0e-06
    lr: 1.0e-03
    lr_schedule: cosine
    lr_final_fraction: 0.01
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: data/walker2d_me_25x25.safetensors
    batch_size: 32
    val_fraction: 0.1
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 80
  gradient_clip_val: 1.0
  log_every_n_steps: 5
  default_root_dir: runs/quickstart/vae
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/quickstart
      name: vae
  callbacks:
    - class_path: callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 10
        n_regions: 25
        num_episodes: 4
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/quickstart/vae/checkpoints
        monitor: rollout/reward_ratio
        mode: max
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_last: false      # last.ckpt comes from the checkpoint below
        auto_insert_metric_name: false
        filename: "epoch{epoch:03d}-reward_ratio{rollout/reward_ratio:.3f}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:              # the latest epoch, also as last.ckpt (resume: --ckpt_path last)
        dirpath: runs/quickstart/vae/checkpoints
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_top_k: 1         # no monitor: keeps the most recent
        save_last: true
        auto_insert_metric_name: false
        filename: "latest-epoch{epoch:04d}"
