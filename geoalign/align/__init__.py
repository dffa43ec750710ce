"""Vehicle-to-map and map-to-vehicle alignment of the drives and the aerial map (docs/vehicle-to-map.md, docs/map-to-vehicle.md)."""
