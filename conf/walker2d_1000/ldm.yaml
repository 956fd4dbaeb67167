# walker2d, 1000-step archive: the LDM of the recipe on stage 3's VAE (conf/walker2d_1000/vae_action100.yaml): the
# measured LDM recipe of conf/walker2d/ldm.yaml (Fourier measure features, condition embedding, clean-latent
# prediction, cosine decay, DPM-Solver++ in 5 steps) at batch 128 with the learning rate doubled, 500 epochs, which
# trains in a quarter of the time of batch 32 for 1000 epochs. For batch 32: `--data.init_args.batch_size 32
# --model.init_args.lr 1.0e-3 --trainer.max_epochs 1000`. Figures: docs/results.md ("The 1000-step archive").
#   pdiff fit --config conf/walker2d_1000/ldm.yaml
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
  init_args:
    vae_checkpoint: runs/walker2d_1000/vae_action100/checkpoints/last.ckpt
    conditioning: measures
    lr: 2.0e-03
data:
  class_path: lightning_pdiff.data.LatentDataModule
  init_args:
    archive_path: data/walker2d_cma_50x50_t1000.safetensors
    val_fraction: 0.0
    batch_size: 128
trainer:
  max_epochs: 500
  default_root_dir: runs/walker2d_1000/ldm
rollout:
  every_n_epochs: 250
