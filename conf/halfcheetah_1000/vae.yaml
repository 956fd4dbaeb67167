# halfcheetah, 1000-step archive (runs/archives/halfcheetah_cma_50x50_t1000.safetensors, 50x50 grid of the two feet's
# contact fractions), stage 1 of the walker2d 1000-step recipe (conf/walker2d_1000/vae.yaml; only the archive and the
# run folders differ, tests/test_configs.py holds them equal). Figures: docs/results.md ("halfcheetah").
#   pdiff fit --config conf/halfcheetah_1000/vae.yaml && pdiff fit --config conf/halfcheetah_1000/vae_action.yaml \
#       && pdiff fit --config conf/halfcheetah_1000/vae_action100.yaml && pdiff fit --config conf/halfcheetah_1000/ldm.yaml
# The archive is not shipped; make it first (docs/archives.md has the command, docs/results.md its SHA-256):
#   pdiff archive generate --env halfcheetah --grid 50 50 --iterations 170 --batch-size 64 --episodes 2 --episode-length 1000 \
#       --seed 0 --checkpoint-every 10 --float16 --algorithm cma_mae --survivors-only --out runs/archives/halfcheetah_cma_50x50_t1000.safetensors
# Shared by every fit (lightning_pdiff/cli/lightning.py; `pdiff fit --config THIS --print_config` shows them): the rollout
# callback, a checkpoint of the best epoch and one of the latest (also last.ckpt, for --ckpt_path last), both in
# <trainer.default_root_dir>/checkpoints at the rollout cadence, TensorBoard logs in <trainer.default_root_dir>/version_N.
seed_everything: 0
model:
  class_path: lightning_pdiff.models.vae.VAEModule
  init_args:
    latent_shape: [16, 4, 4]
data:
  class_path: lightning_pdiff.data.PolicyDataModule
  init_args:
    archive_path: runs/archives/halfcheetah_cma_50x50_t1000.safetensors
    val_fraction: 0.0
trainer:
  max_epochs: 300
  gradient_clip_val: 1.0
  default_root_dir: runs/halfcheetah_1000/vae
rollout:
  every_n_epochs: 100
checkpoint:                  # the best epoch by the whole archive's action error (conf/walker2d_1000/vae.yaml: why)
  monitor: val/action_rel_error
  mode: min
  filename: "epoch{epoch:04d}-action_err{val/action_rel_error:.4f}"
