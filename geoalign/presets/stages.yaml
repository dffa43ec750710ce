# A stage config file for --config (graph, align, train, benchmark): one section per stage, each
# listing only what differs from that stage's defaults. This one changes nothing: it names the
# settings users most often change, at their default values. Every key is a field of the
# section's config class; a finished stage's config.yaml lists them all.
graph:              # GraphConfig, geoalign/graph/config.py
  node_every: 1     # one pose node per this many spins
  loops:
    enabled: true   # LiDAR loop closures between passes
vehicle_to_map:     # VehicleToMapConfig, geoalign/align/vehicle_to_map.py
  every: 10         # a DSM registration at every n-th graph node
  unaries: field    # field | pose
  tau_s: 1.0        # submap: spins in [t_k, t_k + tau]
  orthophoto:       # OrthophotoConfig, geoalign/align/orthophoto.py (map_to_vehicle has one too)
    enabled: true   # false: the labels keep the orthophoto as delivered
map_to_vehicle:     # MapToVehicleConfig, geoalign/align/map_to_vehicle.py
  tile_m: 32.0
  smoothness_sigma_m: 0.15
localizer: {}       # LocalizerConfig fields over the --preset, e.g. steps: 600
