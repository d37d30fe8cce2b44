# "- DINOv2" at the cpu registry preset. There CAGE's encoder box holds make demo's keypoint CNN
# (presets/cpu_cnn.yaml, composed after the experiment's stack, replaces ablations/no_dinov2.yaml's
# choice), so this puts the ablation's encoder back, DP's ResNet from scratch, at the ResNet-18 that
# presets/cpu.yaml shrinks it to on 2 CPU cores (the paper's is ResNet-50).
model:
  init_args:
    encoder: resnet
    resnet: resnet18
# The same 45 minutes as every member, with the cosine schedule ended inside them: ResNet-18 makes about
# 30 steps a minute on 2 cores where the keypoint CNN makes 170 (transport/cage: 4,860 steps in 29
# minutes), so cpu_cnn.yaml's 20 epochs would be cut by its guard at a third of the schedule, the learning
# rate still near its peak. 5 epochs (1,215 steps; validation after the last, as cpu_cnn.yaml's every
# fifth) end it in about 40.
trainer:
  max_epochs: 5
