# Every GPU of the machine with DDP (batch_size stays the global batch; the rollout callback shares its
# rollouts across ranks): pdiff fit --config conf/<env>/vae.yaml --config conf/trainer/ddp.yaml
trainer:
  accelerator: gpu
  devices: -1
  strategy: ddp
  precision: 32-true
