# Transport with CAGE at the paper's configuration (Appendix "Implementation Details"):
# DINOv2-L + LoRA r16, causal perceiver (4 latents, 4 layers), Attn-UNet 256-512-1024, T_o 4, T_a 20.
# A GPU job:   cage fit --config experiments/transport.yaml
# On 2 CPUs:   cage fit --config experiments/transport.yaml --config experiments/presets/cpu.yaml
seed_everything: 42
trainer:
  accelerator: auto
  devices: auto
  precision: bf16-mixed
  max_epochs: 500
  gradient_clip_val: 1.0
  check_val_every_n_epoch: 10
  log_every_n_steps: 10
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        filename: best
        save_last: true
    # Diffusion Policy's EMA (the official CAGE code has none); remove this entry to train without.
    - class_path: cage.callbacks.DiffusionEMA
      init_args:
        power: 0.75
        max_decay: 0.9999
data:
  shards: data/transport
  batch_size: 16
  num_workers: 4
  val_episodes: 0.1
  color_jitter: true
  geometric_augmentation: false
model:
  class_path: cage.policies.CAGE
  init_args:
    cameras: [fixed, in_hand]
    obs_horizon: 4
    action_horizon: 20
    action_representation: relative
    backbone: facebook/dinov2-large
    lr: 1.0e-4
    weight_decay: 1.0e-2
    warmup_steps: 500
    num_inference_steps: 16
