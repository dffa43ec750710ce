# The benchmark on a GPU: the reference's 0.2 m grid.
grid_m: 0.2
extent_m: 51.2
search_m: 2.0
yaw_candidates: 13
yaw_range_deg: 4.0
widths: [16, 32, 64, 64]
embed_dim: 16
steps: 20000
batch: 16
val_every: 1000
val_samples: 256
checkpoint_every: 1000
sample_stride: 1
workers: 4
cpu_threads: 0
