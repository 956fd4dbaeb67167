# walker2d, 1000-step archive (data/walker2d_cma_50x50_t1000.safetensors: 1,235 elites): the measured LDM recipe
# of conf/walker2d/ldm_cpu_fourier.yaml (Fourier measure features, condition embedding, clean-latent prediction,
# cosine decay, DPM-Solver++ in 5 steps) on the VAE of conf/walker2d_1000/vae.yaml. 300 epochs of 39 steps are
# 11,700 optimiser steps, about the 12,000 of the 366-elite recipe.
#   pdiff fit --config conf/walker2d_1000/ldm.yaml
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:
    vae_checkpoint: runs/walker2d_1000/vae/checkpoints/last.ckpt
    conditioning: measures
    condition_embedding: true
    measure_fourier_features: 64
    measure_fourier_scale: 10.0
    model_channels: 64
    channel_mult: [1, 2, 4]
    num_res_blocks: 1
    num_heads: 4
    d_cond: 256
    num_train_steps: 600
    beta_schedule: cosine
    prediction_type: sample
    cond_dropout: 0.1
    lr: 1.0e-03
    lr_schedule: cosine
    lr_final_fraction: 0.01
    # DPM-Solver++(2M), 5 steps: latent recall within 0.01 of 100 DDIM steps on the quickstart model of the
    # shipped archive, 50 latents in 0.065 s on one core against 1.31 s (benchmarks/ldm.py --checkpoint).
    sampler: dpm_solver
    num_sampling_steps: 5
    eta: 0.0
    guidance_scale: 1.0
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/walker2d_cma_50x50_t1000.safetensors
    batch_size: 32
    val_fraction: 0.0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 300
  log_every_n_steps: 10
  default_root_dir: runs/walker2d_1000/ldm
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/walker2d_1000
      name: ldm
  callbacks:
    - class_path: callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 100
        n_regions: 50
        num_episodes: 10
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/walker2d_1000/ldm/checkpoints
        monitor: rollout/mean_error_in_measure
        mode: min
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_last: false      # last.ckpt comes from the checkpoint below
        auto_insert_metric_name: false
        filename: "epoch{epoch:04d}-mem{rollout/mean_error_in_measure:.3f}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:              # the latest epoch, also as last.ckpt (resume: --ckpt_path last)
        dirpath: runs/walker2d_1000/ldm/checkpoints
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_top_k: 1         # no monitor: keeps the most recent
        save_last: true
        auto_insert_metric_name: false
        filename: "latest-epoch{epoch:04d}"
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
