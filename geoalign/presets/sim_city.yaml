# The benchmark: tens of km of driving, every street several times in both directions.
seed: 23
world:
  blocks_x: 9
  blocks_y: 7
  arterial_bulge_m: 320.0
drives:
  runs: 12
  run_length_m: 3500.0
lidar:
  azimuth_resolution_deg: 0.4  # 0.2 deg over 40 km of driving would need ~60 GB of spins
