# Geometric-augmentation ablation (paper, table "Ablation Results w/wo Geometric Augmentations"): random
# perspective (distortion 0.2, p 0.5) + random resized crop (scale 0.6-1, square) on the fixed camera,
# parameters shared by its T_o frames; the paper uses it for every image policy in the L2 evaluation.
# Compose on an image-policy config (CAGE or DP; not RISE-lite, whose cloud is built from the pixels):
#   cage fit --config experiments/transport.yaml --config experiments/ablations/geo_aug.yaml
data:
  geometric_augmentation: true
  geometric_cameras: [fixed]
