# Observation-horizon ablation (paper, table "Ablation Results of the Observation Horizon"): CAGE with
# T_o = 8 (8 perceiver latents over 2 x 8 x 256 tokens, 8 proprio steps). Compose on a CAGE config:
#   cage fit --config experiments/transport.yaml --config experiments/ablations/obs_horizon_8.yaml
model:
  init_args:
    obs_horizon: 8
