# Keep checkpoints (and the registry's `best` alias) by closed-loop success in the simulator instead of by
# validation loss. Compose after a simulated task's config:
#   cage fit --config experiments/transport.yaml --config experiments/selection/closed_loop.yaml
# It replaces the task config's callback list. Every 50 epochs, 6 trials at L0 on the EMA weights (rank 0;
# the other ranks wait): a few minutes on a GPU against the hours of the paper's 500 epochs. On make demo's
# 45-minute CPU budget it does not pay: `cage curve` evaluates the kept checkpoints after the fit instead.
trainer:
  callbacks:
    # The first monitored ModelCheckpoint is the one ExportPolicy registers `best` by. Its every_n_epochs
    # must be ClosedLoopSuccess's: on other epochs the metric does not exist.
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: eval/transport/L0/score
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
        task: transport
        every_n_epochs: 50
        trials: 6
