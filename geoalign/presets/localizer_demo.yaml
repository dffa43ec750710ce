# The README demo: about 4-5 minutes per model on 2 CPU cores (the defaults' 0.4 m grid).
steps: 300
val_every: 100
checkpoint_every: 100
