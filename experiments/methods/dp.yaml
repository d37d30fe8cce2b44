# Diffusion Policy (CNN) as CAGE's baseline, at the configuration of the official CAGE code
# (configs/diffusion_policy.yaml) and the paper's appendix "DP": ResNet-50 from scratch (GroupNorm,
# spatial softmax) per camera, both cameras, T_o 2, T_a 16, no proprioception, FiLM UNet 256-512-1024
# (kernel 5, step embedding 128), 16 DDIM steps. 140,420,618 parameters, as the official baseline.
# Compose after a task config, which it overrides:
#   cage fit --config experiments/transport.yaml --config experiments/methods/dp.yaml
# On 2 CPUs, add --config experiments/presets/cpu_dp.yaml.
data:
  batch_size: 64  # the official DP baseline's batch (CAGE: 16)
model:
  class_path: cage.policies.DP
  init_args:
    cameras: [fixed, in_hand]
    obs_horizon: 2
    action_horizon: 16
    action_representation: relative
    resnet: resnet50
    feature_dim: 512
    unet_down_dims: [256, 512, 1024]
    unet_kernel_size: 5
    unet_step_embed_dim: 128
    lr: 1.0e-4
    weight_decay: 1.0e-6  # the official baseline's (CAGE: 1e-2)
    warmup_steps: 500
    num_inference_steps: 16
