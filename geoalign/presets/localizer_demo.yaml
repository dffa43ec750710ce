# The README demo: about 12-15 minutes per model on 2 CPU cores, two models side by side (the
# defaults' 0.4 m grid). 600 steps at lr 3e-3 reach what 900 at 2e-3 do (docs/notes/localizer.md).
steps: 600
lr: 0.003
val_every: 100
checkpoint_every: 100
# sigma learns the model's own error, not the labels' (floored) sigma: on three demo worlds a
# smaller horizontal RMS and yaw error per window and a better track (docs/tracking.md)
sigma_target: error
