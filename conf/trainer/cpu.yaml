# One CPU process (a laptop): pdiff fit --config conf/<env>/vae.yaml --config conf/trainer/cpu.yaml
trainer:
  accelerator: cpu
  devices: 1
