# The walker2d VAE sized for a 2-core CPU (about 30 minutes), used for the README's fidelity table:
#   pdiff fit --config conf/walker2d/vae_cpu.yaml
# Departs from conf/walker2d/vae.yaml (the paper's settings) where a short CPU run needs it: Adam 1e-3 instead
# of 1e-4, decayed along a cosine to 1e-5 by the last step so the final weights settle, per-parameter
# archive normalisation on (both make the few thousand steps count), the GHN32 decoder (the paper's most
# faithful size: on this archive it halves the training action error of GHN16, 0.058 vs 0.097), no elites
# held out instead of 10% (val_fraction 0: reconstruction asks for every elite, and the rollouts of the CVT
# subset are the validation; val/loss is then computed on training elites), rollouts of the
# 50-region CVT subset with 10 episodes every 50 epochs instead of 50 episodes every 10.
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
    archive_path: data/walker2d_me_25x25.safetensors
    batch_size: 32
    val_fraction: 0.0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1000
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  default_root_dir: runs/walker2d_cpu/vae
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/walker2d_cpu
      name: vae
  callbacks:
    - class_path: callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 50
        n_regions: 50
        num_episodes: 10
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/walker2d_cpu/vae/checkpoints
        monitor: rollout/reward_ratio
        mode: max
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_last: false      # last.ckpt comes from the checkpoint below
        auto_insert_metric_name: false
        filename: "epoch{epoch:04d}-reward_ratio{rollout/reward_ratio:.3f}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:              # the latest epoch, also as last.ckpt (resume: --ckpt_path last)
        dirpath: runs/walker2d_cpu/vae/checkpoints
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_top_k: 1         # no monitor: keeps the most recent
        save_last: true
        auto_insert_metric_name: false
        filename: "latest-epoch{epoch:04d}"
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
