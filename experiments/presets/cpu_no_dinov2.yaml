# "- DINOv2" at the cpu registry preset. There CAGE's encoder box holds make demo's keypoint CNN
# (presets/cpu_cnn.yaml, composed after the experiment's stack, replaces ablations/no_dinov2.yaml's
# choice), so this puts the ablation's encoder back, DP's ResNet from scratch, at presets/cpu.yaml's
# ResNet-18 (the paper's ResNet-50 costs about twice as much a step on 2 CPU cores).
model:
  init_args:
    encoder: resnet
    resnet: resnet18
