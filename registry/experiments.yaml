# Named experiments: a stack of experiments/ configs (composed in order, later wins) plus the evaluation
# protocol. Paths are relative to the project root. Fields:
#   task:       the simulator task the policy is trained and evaluated on (its demonstrations too)
#   method:     cage | dp | rise_lite: picks the preset's configs (registry/presets.yaml)
#   configs:    the config stack
#   label:      the row name in study tables
#   evaluation: levels file (a name shipped with cage.sim or a path) and trials per level; optionally the
#               method's own temporal ensemble (ensemble_horizon, ensemble_k; default CAGE's: 12 and
#               [0.05, 0.05, -0.1]), as `cage evaluate --ensemble_horizon --ensemble_k` take them, or
#               ensemble_k_per_step: k per control step of a chunk's age (RISE's), times the preset's
#               prediction interval
# Train one outside a study: cage fit --config <configs...> [--config <preset configs...>]

transport/cage:
  task: transport
  method: cage
  configs: [experiments/transport.yaml]
  label: CAGE (ours)
  evaluation: {levels: default, trials: 15}

transport/cage-no-attn-unet:
  task: transport
  method: cage
  configs: [experiments/transport.yaml, experiments/ablations/no_attn_unet.yaml]
  label: "- Attn-UNet"
  evaluation: {levels: default, trials: 15}

transport/cage-no-perceiver:
  task: transport
  method: cage
  configs: [experiments/transport.yaml, experiments/ablations/no_perceiver.yaml]
  label: "- Causal Obs. Perceiver"
  evaluation: {levels: default, trials: 15}

transport/cage-no-dinov2:
  task: transport
  method: cage
  configs: [experiments/transport.yaml, experiments/ablations/no_dinov2.yaml]
  label: "- DINOv2"
  evaluation: {levels: default, trials: 15}

transport/cage-obs-horizon-2:
  task: transport
  method: cage
  configs: [experiments/transport.yaml, experiments/ablations/obs_horizon_2.yaml]
  label: "T_o = 2"
  evaluation: {levels: default, trials: 15}

transport/cage-obs-horizon-8:
  task: transport
  method: cage
  configs: [experiments/transport.yaml, experiments/ablations/obs_horizon_8.yaml]
  label: "T_o = 8"
  evaluation: {levels: default, trials: 15}

transport/cage-geo-aug:
  task: transport
  method: cage
  configs: [experiments/transport.yaml, experiments/ablations/geo_aug.yaml]
  label: CAGE + geo. aug.
  evaluation: {levels: default, trials: 15}

transport/dp:
  task: transport
  method: dp
  configs: [experiments/transport.yaml, experiments/methods/dp.yaml]
  label: DP
  evaluation: {levels: default, trials: 15}

transport/rise-lite:
  task: transport
  method: rise_lite
  configs: [experiments/transport.yaml, experiments/methods/rise_lite.yaml]
  label: RISE-lite
  # RISE's protocol (the paper's Table: the ensemble over all T_a steps; RISE's eval.py weighs a chunk
  # exp(-0.01 * its age in steps), newer ones more: k -0.04 at a prediction every 4 steps, -0.01 at every step)
  evaluation: {levels: default, trials: 15, ensemble_horizon: 20, ensemble_k_per_step: -0.01}

dumping/cage:
  task: dumping
  method: cage
  configs: [experiments/transport.yaml, experiments/tasks/dumping.yaml]
  label: CAGE (ours)
  evaluation: {levels: default, trials: 15}

dumping/dp:
  task: dumping
  method: dp
  configs: [experiments/transport.yaml, experiments/methods/dp.yaml, experiments/tasks/dumping.yaml]
  label: DP
  evaluation: {levels: default, trials: 15}

dumping/rise-lite:
  task: dumping
  method: rise_lite
  configs: [experiments/transport.yaml, experiments/methods/rise_lite.yaml, experiments/tasks/dumping.yaml]
  label: RISE-lite
  # RISE's protocol (the paper's Table: the ensemble over all T_a steps; RISE's eval.py weighs a chunk
  # exp(-0.01 * its age in steps), newer ones more: k -0.04 at a prediction every 4 steps, -0.01 at every step)
  evaluation: {levels: default, trials: 15, ensemble_horizon: 20, ensemble_k_per_step: -0.01}
