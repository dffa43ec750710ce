# The benchmark: ~30 km of driving; every street several times in both directions.
seed: 23
world:
  blocks_x: 6
  blocks_y: 5
  arterial_bulge_m: 260.0
drives:
  runs: 10
  run_length_m: 3200.0
lidar:
  azimuth_resolution_deg: 0.6  # the sensor's 0.2 deg over 30 km of driving would need ~25 GB of spins
