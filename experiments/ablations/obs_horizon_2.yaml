# Observation-horizon ablation (paper, table "Ablation Results of the Observation Horizon"): CAGE with
# T_o = 2 (2 perceiver latents, 2 proprio steps in front of the 20 actions). Compose on a CAGE config:
#   cage fit --config experiments/transport.yaml --config experiments/ablations/obs_horizon_2.yaml
model:
  init_args:
    obs_horizon: 2
