# Dumping at the cpu registry preset, for CAGE and DP (composed after presets/cpu_cnn.yaml or
# presets/cpu_dp_cnn.yaml): Transport's number of optimizer steps, so that the cosine schedule ends inside
# the same 45 minutes. A Dumping demonstration is 2.3 times as long as a Transport one (200 frames at
# 10 Hz against 86: grasp, pour, place), so the 20 epochs at batch 32 that gave Transport its 4,860 steps
# (expert revision 2) would be about 11,000 here, cut by the guard at two thirds of the schedule with the
# learning rate still high. 8 epochs are 4,480 steps; validated every 4th, the last included. (Transport
# has 30 epochs since, 6,480 steps; Dumping's 8 stay as measured.)
trainer:
  max_epochs: 8
  check_val_every_n_epoch: 4
