# Two optimizer steps and one validation batch: exercises a whole study in seconds per member.
# Compose after a CPU preset (registry/presets.yaml does): the models stay the CPU presets'.
trainer:
  max_epochs: 1
  max_steps: 2
  limit_train_batches: 2
  limit_val_batches: 1
  check_val_every_n_epoch: 1
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_progress_bar: false
  enable_model_summary: false
  # No checkpoint files (hundreds of MB per member); this list replaces the task config's, keeping EMA.
  enable_checkpointing: false
  callbacks:
    - class_path: cage.callbacks.DiffusionEMA
data:
  batch_size: 4
  num_workers: 0
