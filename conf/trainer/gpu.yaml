# One GPU: pdiff fit --config conf/<env>/vae.yaml --config conf/trainer/gpu.yaml
trainer:
  accelerator: gpu
  devices: 1
  precision: 32-true
