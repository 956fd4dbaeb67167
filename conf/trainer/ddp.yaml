# Every GPU of the machine with DDP (batch_size stays the global batch; the rollout callback shares its
# rollouts across ranks), for the VAE and both LDMs: pdiff fit --config conf/<env>/{vae,ldm,ldm_text}.yaml --config conf/trainer/ddp.yaml
# (no find_unused_parameters: the LDM holds fixed the parameters no step can train; see ConditionalUNet)
trainer:
  accelerator: gpu
  devices: -1
  strategy: ddp
  precision: 32-true
