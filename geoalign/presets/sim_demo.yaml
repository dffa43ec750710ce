# The README demo: a few minutes on 2 cores.
seed: 11
world:
  blocks_x: 4
  blocks_y: 3
drives:
  runs: 3
  run_length_m: 1200.0
lidar:
  azimuth_resolution_deg: 0.6  # the sensor's 0.2 deg would make the demo store ~5 GB
