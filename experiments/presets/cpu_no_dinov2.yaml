# "- DINOv2" at the cpu registry preset. There CAGE's encoder box holds make demo's keypoint CNN
# (presets/cpu_cnn.yaml, composed after the experiment's stack, replaces ablations/no_dinov2.yaml's
# choice), so this puts the ablation's encoder back, DP's ResNet from scratch, at the ResNet-18 that
# presets/cpu.yaml shrinks it to on 2 CPU cores (the paper's is ResNet-50).
model:
  init_args:
    encoder: resnet
    resnet: resnet18
