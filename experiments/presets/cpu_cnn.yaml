# make demo's CAGE: the CPU preset with a small keypoint CNN in the encoder box. Compose after presets/cpu.yaml:
#   --config experiments/transport.yaml --config experiments/presets/cpu.yaml --config experiments/presets/cpu_cnn.yaml
# No pretrained DINOv2 can be had on a CPU-only machine, and a ViT trained from scratch in an hour does not
# learn to find the block (docs/learning-on-cpu.md); spatial-softmax keypoints over a 21 x 21
# map do. The boxes after the encoder are CAGE's: the causal perceiver (T_o latents) and the Attn-UNet.
trainer:
  # The budget: 45 minutes. make demo's 100 demonstrations (90 train episodes) make 216 steps an epoch at
  # batch 32 (247 before expert revision 3's shorter episodes), which trains on ~30 % more samples a second
  # than batch 16 on 2 cores (79 against 60; the batch-16 preset: 17 epochs, 8,381 steps, in 40 minutes on
  # a fast day, 15 in 38 to 43 on others). 30 epochs (6,480 steps) take about 26 minutes at the Zen 5
  # EPYC's 4.2 steps a second; 20 (4,320, 16 to 22 minutes) ended the cosine schedule before the fit had
  # converged: at three training seeds 30 dropped the block in 155 / 111 L0 / L1_bg trials of 180 where 20
  # dropped it in 134 / 92 (docs/learning-on-cpu.md, "30 epochs instead of 20"). On a slower 2-core machine
  # (an AVX2 EPYC made 2.3 to 2.9 steps a second) the guard may end the fit before its schedule does.
  max_epochs: 30
  max_time: "00:00:45:00"
  check_val_every_n_epoch: 5
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        filename: best
        save_last: true
    # Every sixth epoch's weights are kept, for `cage curve` (closed-loop success against training steps).
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: "step{step:06d}"
        auto_insert_metric_name: false
        every_n_epochs: 6
        save_top_k: -1
        # At the end of the training epoch: Lightning otherwise saves only after a validation, and
        # validation runs every fifth epoch (an every-sixth-epoch checkpoint would fall on epoch 30 alone).
        save_on_train_epoch_end: true
    - class_path: cage.callbacks.DiffusionEMA
      init_args:
        power: 0.75
        max_decay: 0.9999
data:
  batch_size: 32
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
    # perceiver_dropout stays the paper's 0.1. With 0, two training seeds of four placed the gripper more
    # precisely, one never learned to reach and one reached nothing at the new background
    # (docs/learning-on-cpu.md, "No dropout in the perceiver, tried"). With perceiver_attention_dropout: 0.0
    # alone, make demo missed its goal (L0 0.80 / 0.60 / 0.53) where another seed did best of all.
    # The batch-16 preset's 1e-3 scaled by sqrt(2) for twice the batch (Adam's square-root rule).
    lr: 1.5e-3
