# experiments/selection/closed_loop.yaml for the Dumping task: checkpoints (and the registry's `best` alias)
# kept by closed-loop success in Dumping. Compose after the Dumping stack:
#   cage fit --config experiments/transport.yaml --config experiments/tasks/dumping.yaml \
#     --config experiments/selection/closed_loop_dumping.yaml
# (a callback list is replaced whole by the config that sets it, so this is the list again, for Dumping.)
trainer:
  callbacks:
    # The first monitored ModelCheckpoint is the one ExportPolicy registers `best` by. Its every_n_epochs
    # must be ClosedLoopSuccess's: on other epochs the metric does not exist.
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: eval/dumping/L0/score
        mode: max
        filename: "success-{epoch}"
        every_n_epochs: 50
        save_top_k: 3
        save_last: true
        save_on_train_epoch_end: true
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        filename: best
    - class_path: cage.callbacks.DiffusionEMA
      init_args:
        power: 0.75
        max_decay: 0.9999
    - class_path: cage.callbacks.ClosedLoopSuccess
      init_args:
        task: dumping
        every_n_epochs: 50
        trials: 6
