# The `hard` variant, laid over any preset (`geoalign simulate --preset tiny --variant hard`):
# what real data does that the defaults leave out. docs/simulator.md, "The hard variant".
world:
  hill_sigma_m: 2.0  # hills: a few metres of relief; roads, drives, GNSS heights and DSM follow
  hill_wavelength_m: 400.0
  moved_car_fraction: 0.8  # most parking slots changed between the aerial and the drive epoch
aerial:
  dsm_point_density_per_m2: 2.0  # USGS 3DEP QL2
  dsm_resolution_m: 1.0  # the cell size QL2 DSMs come in (at 0.5 m most cells would hold no point)
  dsm_from_points: true  # the DSM gridded from those points as an import does, gaps filled
  dark_roof_fraction: 0.1  # roofs that return nothing
  no_return_patches_per_km2: 8.0  # water, dark surfaces
misregistration:
  offset_m: [0.0, 0.0]  # the constant part is the datum shift's alone (the default's 0.8 m could cancel it)
  datum_shift_random_m: [1.5, 2.0]  # horizontal, in a direction drawn from the seed
  datum_shift_m: [0.0, 0.0, 0.2]  # and vertical
  tile_size_m: 200.0  # tiles smaller than the usual 500-1000 m so a small world has seams
  tile_offset_m: [0.1, 0.3]
  strip_width_m: 150.0
  strip_azimuth_deg: 0.0  # north-south flight lines
  strip_offset_m: [0.1, 0.25]
  seam_offset_sigma_z_m: 0.05
drives:
  traffic_per_km: 4.0  # other cars driving while the runs record
lidar:
  motion_compensation: odometry  # raw spins, de-skewed with the noisy odometry as an import does
