# conf/walker2d/ldm_cpu.yaml with the condition also added to the UNet's time embedding (condition_embedding),
# so every ResBlock sees the requested measures, not only the middle cross-attention. Needs the VAE of
# conf/walker2d/vae_cpu.yaml:
#   pdiff fit --config conf/walker2d/ldm_cpu_cond_emb.yaml
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:
    vae_checkpoint: runs/walker2d_cpu/vae/checkpoints/last.ckpt
    conditioning: measures
    condition_embedding: true
    model_channels: 64
    channel_mult: [1, 2, 4]
    num_res_blocks: 1
    num_heads: 4
    d_cond: 256
    num_train_steps: 600
    beta_schedule: cosine
    prediction_type: epsilon
    cond_dropout: 0.1
    lr: 1.0e-03
    num_sampling_steps: 100
    eta: 0.0
    guidance_scale: 1.0
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/walker2d_me_25x25.safetensors
    batch_size: 32
    val_fraction: 0.03
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 2000
  log_every_n_steps: 10
  default_root_dir: runs/walker2d_cpu/ldm_cond_emb
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/walker2d_cpu
      name: ldm_cond_emb
  callbacks:
    - class_path: callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 250
        n_regions: 50
        num_episodes: 10
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/walker2d_cpu/ldm_cond_emb/checkpoints
        monitor: rollout/mean_error_in_measure
        mode: min
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_last: false      # last.ckpt comes from the checkpoint below
        auto_insert_metric_name: false
        filename: "epoch{epoch:04d}-mem{rollout/mean_error_in_measure:.3f}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:              # the latest epoch, also as last.ckpt (resume: --ckpt_path last)
        dirpath: runs/walker2d_cpu/ldm_cond_emb/checkpoints
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_top_k: 1         # no monitor: keeps the most recent
        save_last: true
        auto_insert_metric_name: false
        filename: "latest-epoch{epoch:04d}"
