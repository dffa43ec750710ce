# Tests: seconds on one core. Only what differs from LocalizerConfig's defaults.
grid_m: 0.8
extent_m: 32.0
search_m: 2.4
yaw_candidates: 5
widths: [4, 8]
embed_dim: 4
steps: 20
batch: 2
val_every: 10
val_samples: 4
checkpoint_every: 10
sample_stride: 4
workers: 0
