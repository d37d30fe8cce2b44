# Presets: how big a study runs. `cage study run NAME --preset P`. Fields:
#   configs:    per method, configs composed after the experiment's stack
#   task_configs: per task, configs composed after those (a task's own checkpoint selection)
#   experiment_configs: per experiment, configs composed last (where the method's configs replace a box
#               that experiment changes)
#   args:       extra `cage fit` arguments, for every member
#   data:       the demonstrations each task is trained on (generated once into data/<preset>/<task>)
#   evaluation: overrides of the experiments' protocol (trials, max_steps, video, inference_interval)
# Every member trains on one device (Lightning's DDP would re-run `cage study run` in each rank); members
# run side by side with `cage study run NAME --members [...]` (launch/study.sbatch: one GPU a member).

paper:
  description: the paper's configuration (DINOv2-L, 224 px, 500 epochs); a GPU per member
  # At batch 16 on the member's GPU (the paper: 16 on each of 4 GPUs, 64 in all).
  # Checkpoints and the registry's best alias selected by closed-loop success (every 50 epochs, 6 trials at
  # L0), where a GPU makes the rollouts cheap against the training: in each experiment's own task (the
  # registry refuses a stack that would select a task's checkpoints by another task's success).
  configs:
    cage: [experiments/selection/closed_loop.yaml]
    dp: [experiments/selection/closed_loop.yaml]
    rise_lite: [experiments/selection/closed_loop.yaml]
  task_configs:
    dumping: [experiments/selection/closed_loop_dumping.yaml]
  data: {episodes: 50, image_size: 224}

cpu:
  description: make demo's recipe on 2 CPU cores (a keypoint CNN standing in for DINOv2, 100 demos at 128 px, 45 minutes of training per member)
  # No pretrained DINOv2 on a CPU-only machine, and a ViT trained from scratch in an hour does not find the
  # block (docs/learning-on-cpu.md): CAGE's encoder box holds make demo's keypoint CNN and DP
  # gets the same CNN, so the boxes after the encoder are what the table compares. Where that replaces a
  # box an experiment changes, experiment_configs puts the experiment's back. At T_o 2 (make demo's)
  # transport/cage-obs-horizon-2 trains what transport/cage trains.
  configs:
    cage: [experiments/presets/cpu.yaml, experiments/presets/cpu_cnn.yaml]
    dp: [experiments/presets/cpu_dp.yaml, experiments/presets/cpu_dp_cnn.yaml]
    rise_lite: [experiments/presets/cpu_rise_lite.yaml]
  experiment_configs:
    transport/cage-no-dinov2: [experiments/presets/cpu_no_dinov2.yaml]
    transport/cage-obs-horizon-8: [experiments/ablations/obs_horizon_8.yaml]
    # Dumping's demonstrations are 2.3 times as long as Transport's: Transport's step count, in epochs.
    dumping/cage: [experiments/presets/cpu_dumping.yaml]
    dumping/dp: [experiments/presets/cpu_dumping.yaml]
    dumping/rise-lite: [experiments/presets/cpu_dumping_rise_lite.yaml]
  data: {episodes: 100, image_size: 128}
  # A prediction every control step, as make demo evaluates: the simulator waits for the policy.
  evaluation: {inference_interval: 1}

smoke:
  description: every code path in seconds per member (two optimizer steps, one trial per level); numbers mean nothing
  configs:
    cage: [experiments/presets/cpu.yaml, experiments/presets/smoke.yaml]
    dp: [experiments/presets/cpu_dp.yaml, experiments/presets/smoke.yaml]
    rise_lite: [experiments/presets/cpu_rise_lite.yaml, experiments/presets/smoke.yaml]
  data: {episodes: 2, image_size: 96}
  evaluation: {trials: 1, max_steps: 8, video: false}
