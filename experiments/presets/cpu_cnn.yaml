# make demo's CAGE: the CPU preset with a small keypoint CNN in the encoder box. Compose after presets/cpu.yaml:
#   --config experiments/transport.yaml --config experiments/presets/cpu.yaml --config experiments/presets/cpu_cnn.yaml
# No pretrained DINOv2 can be had on a CPU-only machine, and a ViT trained from scratch in an hour does not
# learn to find the block (README, "What limits the CPU preset"); spatial-softmax keypoints over a 21 x 21
# map do. The boxes after the encoder are CAGE's: the causal perceiver (T_o latents) and the Attn-UNet.
trainer:
  # The budget: 45 minutes. make demo's 100 demonstrations (90 train episodes) make 493 steps an epoch:
  # 15 epochs (7,395 steps) took 38 to 43 minutes on 2 cores (3.2 to 2.9 steps/s), and the learning curve
  # still climbed at the end; 17 (8,381 steps) fit on the faster days, the guard keeps the budget on a
  # slower one.
  max_epochs: 17
  max_time: "00:00:45:00"
  check_val_every_n_epoch: 5
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        filename: best
        save_last: true
    # Every third epoch's weights are kept, for `cage curve` (closed-loop success against training steps).
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: "step{step:06d}"
        auto_insert_metric_name: false
        every_n_epochs: 3
        save_top_k: -1
        # At the end of the training epoch: Lightning otherwise saves only after a validation, and
        # validation runs every fifth epoch (an every-third-epoch checkpoint would fall on epoch 15 alone).
        save_on_train_epoch_end: true
    - class_path: cage.callbacks.DiffusionEMA
      init_args:
        power: 0.75
        max_decay: 0.9999
data:
  # Brightness, contrast and saturation still jitter; the hue shift's RGB-HSV round trip was over half of
  # the loader's time, and the loader shares the 2 cores with the step.
  hue_jitter: 0.0
model:
  init_args:
    encoder: cnn
    cnn_channels: [32, 32, 32, 32]
    token_dim: 128
    obs_horizon: 2
    # Without the prefix the UNet cannot continue the motion it sees instead of reading the images.
    proprio_prefix: false
    unet_down_dims: [64, 128]
