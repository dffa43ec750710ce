# The README demo and the benchmark on demo worlds: about 12-15 minutes per model alone on 2 idle
# CPU cores (the defaults' 0.4 m grid). 300 steps left models on other demo seeds undertrained
# (seed 1, vehicle-to-map DSM: longitudinal RMS 0.102 m at 300 steps, 0.061 m at 900, where NCC
# gives 0.108 m; validation error still falling at 300: docs/localizer.md).
steps: 900
val_every: 300
checkpoint_every: 100
