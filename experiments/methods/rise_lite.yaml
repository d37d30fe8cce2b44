# RISE-lite: RISE (official rise-policy/RISE configuration) with a pure-PyTorch point-cloud encoder in
# place of MinkowskiEngine. Fixed camera only (RGB-D), T_o 1, T_a 20, no proprioception, absolute actions
# in the fixed camera's frame; the cloud is cropped to RISE's WORKSPACE_MIN/MAX [-0.5,-0.5,0]..[0.5,0.5,1.0]
# m (camera frame) and voxelized at 5 mm. RISE's augmentation: the spatial one (a random rigid motion of
# the cloud and the actions, +-0.2 m and +-30 degrees per axis about the cloud's centroid) and colour
# jitter with p 0.2; the actions are normalized with RISE's TRANS_MIN/MAX widened by the 0.2 m shift, as
# RISE's README advises with the augmentation on, and width 0.11 m. Optimizer as RISE's train.py (AdamW
# 3e-4, betas 0.95/0.999, wd 1e-6, 2000 warm-up steps); trainer, EMA and clipping stay the task's.
# Needs shards with depth + intrinsics + extrinsics of `fixed`.
# Compose after a task config, which it overrides:
#   cage fit --config experiments/transport.yaml --config experiments/methods/rise_lite.yaml
# On 2 CPUs, add --config experiments/presets/cpu_rise_lite.yaml.
data:
  color_jitter: true  # the paper enables RISE's colour jitter "for fair generalization comparisons"
  color_jitter_p: 0.2  # RISE's
  geometric_augmentation: false  # image warps would no longer line up with the depth pixels
  workspace_low: [-0.7, -0.7, -0.2]
  workspace_high: [0.7, 0.7, 1.2]
  width_max: 0.11
model:
  class_path: cage.policies.RISELite
  init_args:
    camera: fixed
    action_horizon: 20
    image_size: 224
    resize_size: 224
    workspace_low: [-0.5, -0.5, 0.0]
    workspace_high: [0.5, 0.5, 1.0]
    voxel_size: 0.005
    max_tokens: 100
    token_dim: 512
    encoder_layers: 4
    decoder_layers: 1
    unet_down_dims: [256, 512]
    unet_kernel_size: 5
    unet_step_embed_dim: 256
    lr: 3.0e-4
    betas: [0.95, 0.999]
    weight_decay: 1.0e-6
    warmup_steps: 2000
    spatial_translation: 0.2
    spatial_rotation: 30.0
    num_inference_steps: 16  # the paper's comparison table (RISE's eval: 20)
