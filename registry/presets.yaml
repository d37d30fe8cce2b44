# Presets: how big a study runs. `cage study run NAME --preset P`. Fields:
#   configs:    per method, configs composed after the experiment's stack
#   task_configs: per task, configs composed after those (a task's own checkpoint selection)
#   args:       extra `cage fit` arguments, for every member
#   data:       the demonstrations each task is trained on (generated once into data/<preset>/<task>)
#   evaluation: overrides of the experiments' protocol (trials, max_steps, video)

paper:
  description: the paper's configuration (DINOv2-L, 224 px, 500 epochs); a GPU per member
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
  description: the CPU presets (small models, 128 px data), about an hour of training per member on 2 cores
  configs:
    cage: [experiments/presets/cpu.yaml]
    dp: [experiments/presets/cpu_dp.yaml]
    rise_lite: [experiments/presets/cpu_rise_lite.yaml]
  data: {episodes: 50, image_size: 128}

smoke:
  description: every code path in seconds per member (two optimizer steps, one trial per level); numbers mean nothing
  configs:
    cage: [experiments/presets/cpu.yaml, experiments/presets/smoke.yaml]
    dp: [experiments/presets/cpu_dp.yaml, experiments/presets/smoke.yaml]
    rise_lite: [experiments/presets/cpu_rise_lite.yaml, experiments/presets/smoke.yaml]
  data: {episodes: 2, image_size: 96}
  evaluation: {trials: 1, max_steps: 8, video: false}
