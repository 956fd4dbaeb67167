# Tiny recipe for the tests of `pdiff distill` (tests/test_distill.py): the stages of the default recipe
# (lightning_pdiff/recipe.py) at the sizes of tests/conf/vae_tiny.yaml and ldm_tiny.yaml, a few optimiser steps each,
# for a 30-elite walker2d fixture archive with (16, 16) policies and 50-step episodes. Rollouts of a 4-region CVT
# subset (8 policies: 2 slices of 4, 2 episodes), the rollout shape the evaluation tests compile.
#   pdiff distill ARCHIVE --out DIR --recipe tests/conf/distill_tiny.yaml --chunk-size 4
name: tiny
seed_everything: 0
stages:
  - name: vae/1_params
    trains: the tiny VAE on the parameter loss
    steps: 6                   # 24 training elites at batch 8: 3 steps an epoch, 2 epochs
    rollout_every_steps: 3
    config:
      model:
        class_path: lightning_pdiff.models.vae.VAEModule
        init_args: &vae
          latent_shape: [4, 4, 4]
          ghn_hidden: 8
          encoder_channels: 8
          encoder_hidden: 16
          normalize: true
          kl_coef: 1.0e-06
          lr: 1.0e-03
      data: &data
        class_path: lightning_pdiff.data.PolicyDataModule
        init_args:
          batch_size: 8
          val_fraction: 0.2
      trainer: &trainer
        accelerator: cpu
        devices: 1
        gradient_clip_val: 1.0
        log_every_n_steps: 1
        enable_progress_bar: false
        enable_model_summary: false
      rollout: &rollout
        n_regions: 4
        num_episodes: 2
        episode_length: 50
        slice_size: 4
      checkpoint: &checkpoint
        monitor: val/action_rel_error
        mode: min
        filename: "epoch{epoch:03d}-action_err{val/action_rel_error:.4f}"
  - name: vae/2_action
    trains: the tiny VAE with the action loss
    steps: 9
    rollout_every_steps: 3
    inputs:
      model.init_args.init_weights: vae/1_params
    config:
      model:
        class_path: lightning_pdiff.models.vae.VAEModule
        init_args:
          <<: *vae
          functional_weight: 1.0
      data: *data
      trainer: *trainer
      rollout: *rollout
      checkpoint: *checkpoint
  - name: ldm
    trains: the tiny LDM on stage 2's latents
    steps: 4
    rollout_every_steps: 3
    inputs:
      model.init_args.vae_checkpoint: vae/2_action
    config:
      model:
        class_path: lightning_pdiff.models.ldm.LatentDiffusionModule
        init_args:
          conditioning: measures
          model_channels: 8
          channel_mult: [1, 2, 4]
          norm_groups: 4
          num_heads: 2
          d_cond: 16
          measure_hidden: 16
          measure_fourier_features: 8
          num_train_steps: 100
          local_files_only: true
      data:
        class_path: lightning_pdiff.data.LatentDataModule
        init_args:
          batch_size: 8
          val_fraction: 0.2
      trainer:
        accelerator: cpu
        devices: 1
        log_every_n_steps: 1
        enable_progress_bar: false
        enable_model_summary: false
      rollout: *rollout
      checkpoint:
        monitor: rollout/reward_ratio
        mode: max
        filename: "epoch{epoch:03d}-reward_ratio{rollout/reward_ratio:.3f}"
reports:
  - {out: report, stage: ldm}
  - {out: report_vae, stage: vae/2_action, optional: true}
