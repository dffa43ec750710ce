# Tests: builds in seconds. Two short runs over a 2x2 grid with its arterial and overpass.
seed: 7
world:
  blocks_x: 2
  blocks_y: 2
  block_size_m: 90.0
  arterial_bulge_m: 70.0
  changed_building_fraction: 0.15
drives:
  runs: 2
  run_length_m: 450.0
lidar:
  azimuth_resolution_deg: 1.0  # coarser than the sensor's 0.2 deg: a store of ~150 MB, not GBs
  max_range_m: 120.0
aerial:
  margin_m: 40.0
