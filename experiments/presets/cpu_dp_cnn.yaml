# DP on make demo's budget: the keypoint CNN of make demo's CAGE (presets/cpu_cnn.yaml) per camera in place
# of ResNet-18, its trainer (30 epochs at batch 32, the 45-minute guard), learning rate and UNet widths, so
# that CAGE and DP differ only in what comes after the encoder (the causal perceiver and the Attn-UNet
# against one feature per camera and frame and the FiLM UNet). With presets/cpu_dp.yaml's 64-128-256 UNet
# DP trained at about 1.6 steps a second against CAGE's 2.6-2.9 (different runs, not side by side), so the
# guard would have cut its schedule short; with 64-128 it ran 20 epochs in 25 minutes on an AVX2 EPYC and
# 4,320 steps in 15 on a Zen 5 one. DP's measured runs had 20 epochs, when make demo's CAGE had 20; both
# went to 30 together, so that a study's members stay step for step alike. Compose after
# presets/cpu_dp.yaml:
#   --config experiments/transport.yaml --config experiments/methods/dp.yaml \
#   --config experiments/presets/cpu_dp.yaml --config experiments/presets/cpu_dp_cnn.yaml
trainer:
  max_epochs: 30
  max_time: "00:00:45:00"
  check_val_every_n_epoch: 5
data:
  batch_size: 32
  hue_jitter: 0.0
model:
  init_args:
    encoder: cnn
    cnn_channels: [32, 32, 32, 32]
    unet_down_dims: [64, 128]
    lr: 1.5e-3
