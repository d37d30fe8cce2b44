# A small Diffusion Policy that trains on 2 CPU cores: same classes, ResNet-18 (GroupNorm, spatial
# softmax) on 84 px crops, narrow FiLM UNet. The trainer and data keys are those of presets/cpu.yaml.
# Compose after the method config:
#   --config experiments/transport.yaml --config experiments/methods/dp.yaml --config experiments/presets/cpu_dp.yaml
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 22
  check_val_every_n_epoch: 11
  log_every_n_steps: 5
data:
  batch_size: 16
  num_workers: 0
model:
  init_args:
    image_size: 84
    resize_size: 96
    resnet: resnet18
    feature_dim: 128
    unet_down_dims: [64, 128, 256]
    unet_step_embed_dim: 64
    lr: 3.0e-4
    warmup_steps: 50
