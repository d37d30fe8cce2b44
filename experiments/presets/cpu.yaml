# A small CAGE that trains on 2 CPU cores: same classes, random-init tiny DINOv2, narrow perceiver and UNet.
# Compose after a task config:  --config experiments/transport.yaml --config experiments/presets/cpu.yaml
# It also fits CAGE's ablations (compose it last, after experiments/ablations/*.yaml): keys of boxes an
# ablation does not use are inert, and `resnet: resnet18` shrinks the "- DINOv2" encoder. Policies with
# other arguments have their own presets (cpu_dp.yaml, cpu_rise_lite.yaml): a preset names the knobs
# of one policy class, and jsonargparse rejects the keys another class does not have.
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  # 22 epochs of the 50-demo set (5,544 steps) fit the one-hour budget: 54 minutes measured on 2 cores.
  max_epochs: 22
  check_val_every_n_epoch: 11
  log_every_n_steps: 5
data:
  batch_size: 16
  # On 2 cores a loader process competes with training for them: loading inline was ~20 % faster.
  num_workers: 0
model:
  init_args:
    image_size: 84
    resize_size: 96
    backbone: vits14
    backbone_overrides:
      hidden_size: 96
      num_hidden_layers: 4
      num_attention_heads: 3
      image_size: 84
    # No pretrained weights here: a frozen random base would leave LoRA adapting features that mean
    # nothing (61,696 trainable encoder weights of 570,304), so the whole tiny DINOv2 trains.
    train_backbone: true
    token_dim: 128
    lora_rank: 8
    lora_alpha: 8
    resnet: resnet18
    perceiver_layers: 2
    perceiver_heads: 4
    unet_down_dims: [64, 128, 256]
    unet_heads: 4
    unet_step_embed_dim: 128
    # 1e-3, not the paper's 1e-4: small models from scratch, a one-hour budget (train loss after 300
    # steps: 0.06 at 1e-3, 0.115 at 3e-4).
    lr: 1.0e-3
    warmup_steps: 50
