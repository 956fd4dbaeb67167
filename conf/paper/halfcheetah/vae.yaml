# Paper replica, VAE for halfcheetah: conf/halfcheetah/vae.yaml (the paper's hyperparameters, same data and
# training) with the research code's networks (SumeetBatra/diffusion_models): its full-resolution CNN
# encoder and its graph-hypernetwork decoder (MLP_GHN: every weight matrix sliced from one predicted
# max-size matrix) with its obs-normaliser decoder. Parameter counts and where the replica differs: README,
# "Paper replica".
#   pdiff fit --config conf/paper/halfcheetah/vae.yaml [--config conf/trainer/gpu.yaml]
# Data: make an archive first, e.g.
#   pdiff archive generate --env halfcheetah --out data/halfcheetah.safetensors --float16
# or convert a PPGA/pyribs one: pdiff archive convert SRC data/halfcheetah.safetensors --trust-pickle --env halfcheetah
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:                 # obs/action sizes and hidden widths come from the archive
    latent_shape: [4, 4, 4]
    ghn_hidden: 16
    encoder_type: research   # the research code's encoder and decoder
    decoder_type: research
    normalize: false
    kl_coef: 1.0e-06
    functional_weight: 0.0
    lr: 1.0e-04
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: data/halfcheetah.safetensors
    batch_size: 32           # global batch, divided across DDP processes
    val_fraction: 0.1
trainer:
  max_epochs: 500
  gradient_clip_val: 1.0
  check_val_every_n_epoch: 1
  default_root_dir: runs/paper/halfcheetah/vae
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/paper/halfcheetah
      name: vae
  callbacks:
    - class_path: callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 10   # the paper: every 10 epochs
        n_regions: 50        # CVT subset of 50 elites
        num_episodes: 50     # 50 episodes per policy; episode length from the archive
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/paper/halfcheetah/vae/checkpoints
        monitor: rollout/reward_ratio
        mode: max
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_last: false      # last.ckpt comes from the checkpoint below
        auto_insert_metric_name: false
        filename: "epoch{epoch:04d}-reward_ratio{rollout/reward_ratio:.3f}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:              # the latest epoch, also as last.ckpt (resume: --ckpt_path last)
        dirpath: runs/paper/halfcheetah/vae/checkpoints
        every_n_epochs: ${trainer.callbacks[0].init_args.every_n_epochs}
        save_top_k: 1         # no monitor: keeps the most recent
        save_last: true
        auto_insert_metric_name: false
        filename: "latest-epoch{epoch:04d}"
