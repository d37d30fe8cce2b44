# Studies: grids over registry experiments, trained and evaluated by `cage study run NAME`, tabulated
# from MLflow by `cage study report NAME`. Fields:
#   description: what the study reproduces
#   experiments: members (registry/experiments.yaml), in table order
#   levels:      the levels each member is evaluated at (table columns, in order)
#   stages:      the stages shown per level (default: all of the task's)

ablations:
  description: 'Paper Table "Ablation Results in Transport Task": components removed one at a time from CAGE'
  experiments: [transport/cage, transport/cage-no-attn-unet, transport/cage-no-perceiver, transport/cage-no-dinov2, transport/dp]
  levels: [L0, L1_bg, L1_obj, L1_cam]
  stages: [reach, grasp, drop]

generalization:
  description: 'Paper Tables of the Transport and Dumping results: CAGE, DP and RISE-lite from L0 to L2'
  experiments: [transport/cage, transport/dp, transport/rise-lite, dumping/cage, dumping/dp, dumping/rise-lite]
  levels: [L0, L1_bg, L1_obj, L1_cam, L2]

obs-horizon:
  description: 'Paper Table "Ablation Results of the Observation Horizon": T_o = 2, 4, 8 at L0'
  experiments: [transport/cage-obs-horizon-2, transport/cage, transport/cage-obs-horizon-8]
  levels: [L0]
  stages: [reach, grasp, drop]

geo-aug:
  description: 'Paper Table "Ablation Results w/wo Geometric Augmentations": camera shift and L2'
  experiments: [transport/cage, transport/cage-geo-aug]
  levels: [L1_cam, L2]
