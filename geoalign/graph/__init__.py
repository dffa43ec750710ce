"""The self-consistent factor graph of every drive: GNSS + odometry + LiDAR loop closures (docs/graph.md)."""
