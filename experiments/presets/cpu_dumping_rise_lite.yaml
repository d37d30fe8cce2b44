# Dumping at the cpu registry preset, for RISE-lite (composed after presets/cpu_rise_lite.yaml):
# Transport's number of optimizer steps, as presets/cpu_dumping.yaml does for CAGE and DP. Its 15 epochs
# at batch 16 are 7,290 steps on Transport's demonstrations, about 17,000 on Dumping's (2.3 times as
# long); 6 epochs are about 6,700 (CAGE's 560 steps an epoch at batch 32, doubled), validated every
# 3rd, the last included.
trainer:
  max_epochs: 6
  check_val_every_n_epoch: 3
