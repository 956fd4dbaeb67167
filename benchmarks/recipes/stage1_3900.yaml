# The default recipe (lightning_pdiff/recipe.py) with stage 1 cut from 11,700 to 3,900 optimiser steps: the step cut
# measured in docs/results.md ("pdiff distill on every archive"). It ran as /tmp/bench/stage1_3900.yaml:
#   pdiff distill data/walker2d_cma_50x50_t1000.safetensors --out runs/distill/walker2d_1000_s1_3900 --recipe benchmarks/recipes/stage1_3900.yaml
name: 1000-step, stage 1 at 3,900 steps
seed_everything: 0
stages:
- name: vae/1_params
  trains: the VAE on the parameter loss
  steps: 3900
  rollout_every_steps: 3900
  inputs: {}
  config:
    model:
      class_path: lightning_pdiff.models.vae.VAEModule
      init_args:
        latent_shape:
        - 16
        - 4
        - 4
    data:
      class_path: lightning_pdiff.data.PolicyDataModule
      init_args:
        batch_size: 32
        val_fraction: 0.0
    trainer:
      gradient_clip_val: 1.0
    checkpoint:
      monitor: val/action_rel_error
      mode: min
      filename: epoch{epoch:04d}-action_err{val/action_rel_error:.4f}
    rollout:
      num_episodes: 2
- name: vae/2_action10
  trains: the VAE with the action loss at weight 10
  steps: 3900
  rollout_every_steps: 3900
  inputs:
    model.init_args.init_weights: vae/1_params
  config:
    model:
      class_path: lightning_pdiff.models.vae.VAEModule
      init_args:
        latent_shape:
        - 16
        - 4
        - 4
        functional_weight: 10.0
        lr: 0.0003
    data:
      class_path: lightning_pdiff.data.PolicyDataModule
      init_args:
        batch_size: 32
        val_fraction: 0.0
    trainer:
      gradient_clip_val: 1.0
    checkpoint:
      monitor: val/action_rel_error
      mode: min
      filename: epoch{epoch:04d}-action_err{val/action_rel_error:.4f}
    rollout:
      num_episodes: 2
- name: vae/3_action100
  trains: the VAE with the action loss at weight 100
  steps: 9750
  rollout_every_steps: 3900
  inputs:
    model.init_args.init_weights: vae/2_action10
  config:
    model:
      class_path: lightning_pdiff.models.vae.VAEModule
      init_args:
        latent_shape:
        - 16
        - 4
        - 4
        functional_weight: 100.0
        lr: 0.0003
    data:
      class_path: lightning_pdiff.data.PolicyDataModule
      init_args:
        batch_size: 32
        val_fraction: 0.0
    trainer:
      gradient_clip_val: 1.0
    checkpoint:
      monitor: val/action_rel_error
      mode: min
      filename: epoch{epoch:04d}-action_err{val/action_rel_error:.4f}
    rollout:
      num_episodes: 2
- name: ldm
  trains: the measure-conditioned LDM on stage 3's latents
  steps: 5000
  rollout_every_steps: 2500
  inputs:
    model.init_args.vae_checkpoint: vae/3_action100
  config:
    model:
      class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
      init_args:
        conditioning: measures
        lr: 0.002
    data:
      class_path: lightning_pdiff.data.LatentDataModule
      init_args:
        batch_size: 128
        val_fraction: 0.0
    rollout:
      num_episodes: 2
reports:
- out: report
  stage: ldm
- out: report_vae
  stage: vae/3_action100
  optional: true
